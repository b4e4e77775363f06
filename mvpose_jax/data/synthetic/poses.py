"""Clinician poses of an operating room, by forward kinematics with joint-angle limits."""

from __future__ import annotations

import dataclasses

import numpy as np

from mvpose_jax.data.synthetic.primitives import cross3
from mvpose_jax.skeleton import (
    HEAD,
    LELB,
    LHIP,
    LSHO,
    LWRI,
    NECK,
    NUM_JOINTS,
    RELB,
    RHIP,
    RSHO,
    RWRI,
)

POSE_KINDS = (
    "standing",
    "leaning",
    "reaching",
    "arms_raised",
    "arms_crossed",
    "bending",
    "walking",
)

#: joint-angle limits (degrees): (low, high).
LIMITS = {
    "trunk_pitch": (-10.0, 85.0),
    "trunk_roll": (-20.0, 20.0),
    "trunk_twist": (-35.0, 35.0),
    "head_pitch": (-40.0, 60.0),
    "head_yaw": (-60.0, 60.0),
    "shoulder_flex": (-45.0, 175.0),
    "shoulder_abd": (0.0, 160.0),
    "elbow_flex": (0.0, 145.0),
    "elbow_dir": (-40.0, 95.0),
    "knee_flex": (0.0, 60.0),
}

_UP = np.array([0.0, 0.0, 1.0])


@dataclasses.dataclass
class PoseParams:
    """Angles in degrees and a stride as a fraction of the body height H.

    The angles are in a person's frame (forward f, left l, up u = room z): trunk pitch
    (forward lean), roll and twist; head pitch and yaw; per arm shoulder flexion (forward
    swing from hanging), abduction (sideways), elbow flexion and the direction of the elbow
    bend (0 = the forearm swings forward, positive = toward the body's midline); legs with a
    stride and a knee flexion. Body proportions follow standard anthropometric ratios of H
    (hip joint 0.53 H, neck 0.84 H, upper arm 0.186 H, forearm 0.146 H, thigh 0.245 H, shin
    0.246 H). The pose kinds (:data:`POSE_KINDS`, the clinician repertoire): ``standing``,
    ``leaning`` (over the table), ``reaching``, ``arms_raised``, ``arms_crossed``,
    ``bending`` and ``walking``.
    """

    trunk_pitch: float = 0.0
    trunk_roll: float = 0.0
    trunk_twist: float = 0.0
    head_pitch: float = 0.0
    head_yaw: float = 0.0
    left_arm: tuple[float, float, float, float] = (0.0, 8.0, 10.0, 0.0)
    right_arm: tuple[float, float, float, float] = (0.0, 8.0, 10.0, 0.0)
    stride: float = 0.0
    knee_flex: float = 3.0

    def clipped(self) -> PoseParams:
        c = lambda x, k: float(np.clip(x, *LIMITS[k]))
        arm = lambda a: (
            c(a[0], "shoulder_flex"),
            c(a[1], "shoulder_abd"),
            c(a[2], "elbow_flex"),
            c(a[3], "elbow_dir"),
        )
        return PoseParams(
            c(self.trunk_pitch, "trunk_pitch"),
            c(self.trunk_roll, "trunk_roll"),
            c(self.trunk_twist, "trunk_twist"),
            c(self.head_pitch, "head_pitch"),
            c(self.head_yaw, "head_yaw"),
            arm(self.left_arm),
            arm(self.right_arm),
            float(np.clip(self.stride, -0.3, 0.3)),
            c(self.knee_flex, "knee_flex"),
        )


def _rot(v, axis, deg):
    """Rodrigues rotation of v about the unit ``axis`` by ``deg`` degrees."""
    t = np.deg2rad(deg)
    return v * np.cos(t) + cross3(axis, v) * np.sin(t) + axis * np.dot(axis, v) * (1 - np.cos(t))


def _unit(v, fallback=_UP):
    n = np.linalg.norm(v)
    return v / n if n > 1e-9 else np.asarray(fallback, np.float64)


def sample_pose(rng: np.random.Generator, kind: str) -> PoseParams:
    """Draws the angles of one pose of ``kind`` (one of :data:`POSE_KINDS`), clipped to limits."""
    if kind not in POSE_KINDS:
        raise ValueError(f"sample_pose: unknown pose kind {kind!r}; choose from {POSE_KINDS}")
    u = rng.uniform

    def relaxed_arm():
        return (u(-15, 35), u(4, 25), u(5, 80), u(-10, 60))

    p = PoseParams(
        trunk_pitch=u(-3, 12),
        trunk_roll=u(-5, 5),
        trunk_twist=u(-15, 15),
        head_pitch=u(-10, 30),
        head_yaw=u(-35, 35),
        left_arm=relaxed_arm(),
        right_arm=relaxed_arm(),
        stride=u(-0.05, 0.05),
        knee_flex=u(0, 10),
    )
    if kind == "leaning":
        p.trunk_pitch = u(20, 50)
        p.head_pitch = u(0, 35)
        p.left_arm = (p.trunk_pitch + u(10, 60), u(5, 30), u(10, 90), u(0, 70))
        p.right_arm = (p.trunk_pitch + u(10, 60), u(5, 30), u(10, 90), u(0, 70))
        p.knee_flex = u(0, 20)
    elif kind == "reaching":
        p.trunk_pitch = u(0, 30)
        reach = (u(60, 125), u(5, 45), u(0, 35), u(-20, 40))
        if rng.random() < 0.5:
            p.left_arm = reach
        else:
            p.right_arm = reach
        if rng.random() < 0.3:
            p.left_arm, p.right_arm = reach, (u(50, 110), u(5, 40), u(0, 45), u(-20, 40))
    elif kind == "arms_raised":
        p.head_pitch = u(-35, 5)
        raised = lambda: (u(110, 170), u(10, 60), u(0, 70), u(-30, 60))
        p.left_arm = raised()
        p.right_arm = raised() if rng.random() < 0.7 else relaxed_arm()
    elif kind == "arms_crossed":
        p.trunk_pitch = u(-5, 8)
        p.left_arm = (u(15, 40), u(10, 25), u(95, 130), u(65, 90))
        p.right_arm = (u(15, 40), u(10, 25), u(95, 130), u(65, 90))
    elif kind == "bending":
        p.trunk_pitch = u(45, 80)
        p.head_pitch = u(-25, 20)
        p.knee_flex = u(10, 45)
        p.left_arm = (p.trunk_pitch + u(-20, 40), u(5, 30), u(0, 90), u(-10, 60))
        p.right_arm = (p.trunk_pitch + u(-20, 40), u(5, 30), u(0, 90), u(-10, 60))
    elif kind == "walking":
        p.stride = u(0.12, 0.25) * (1 if rng.random() < 0.5 else -1)
        swing = u(10, 30) * np.sign(p.stride)
        p.left_arm = (-swing + u(-5, 5), u(5, 15), u(10, 40), u(0, 30))
        p.right_arm = (swing + u(-5, 5), u(5, 15), u(10, 40), u(0, 30))
        p.knee_flex = u(5, 25)
    return p.clipped()


@dataclasses.dataclass
class PosedSkeleton:
    """A posed body in the room frame.

    Attributes:
      joints: (10, 3) MVOR joints, mm.
      legs: (4, 3) l_knee, r_knee, l_ankle, r_ankle, mm.
      height: body height H, mm.
    """

    joints: np.ndarray
    legs: np.ndarray
    height: float


def pose_skeleton(
    params: PoseParams, *, height: float, position, yaw_deg: float, floor_z: float
) -> PosedSkeleton:
    """Forward kinematics of a standing person.

    Args:
      params: pose angles (clipped to :data:`LIMITS` here).
      height: body height H, mm (1450–2100).
      position: (2,) room-frame (x, y) of the point on the floor below the feet's centre, mm.
      yaw_deg: facing direction, degrees counter-clockwise from the room's +x axis.
      floor_z: floor height, mm.
    """
    if not 1450.0 <= height <= 2100.0:
        raise ValueError(f"pose_skeleton: body height {height:.0f} mm outside 1450–2100 mm")
    p = params.clipped()
    h = float(height)
    yaw = np.deg2rad(yaw_deg)
    f = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    l = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    base = np.array([position[0], position[1], floor_z], np.float64)
    thigh, shin, ankle_h = 0.245 * h, 0.246 * h, 0.039 * h
    hip_w = 0.075 * h
    stride = p.stride * h
    feet = [
        base + l * (hip_w + 0.01 * h) + f * stride / 2 + ankle_h * _UP,
        base - l * (hip_w + 0.01 * h) - f * stride / 2 + ankle_h * _UP,
    ]
    # Pelvis: shifted back when the trunk leans, lowered by the knee flexion.
    pitch = np.deg2rad(p.trunk_pitch)
    pel_xy = base - f * 0.12 * h * np.sin(max(pitch, 0.0))
    knee = np.deg2rad(p.knee_flex)
    reach = np.sqrt(thigh**2 + shin**2 + 2 * thigh * shin * np.cos(knee)) * 0.995
    hip_z = np.inf
    hips = [pel_xy + l * hip_w, pel_xy - l * hip_w]
    for hp, ft in zip(hips, feet):
        horiz = np.linalg.norm((hp - ft)[:2])
        hip_z = min(hip_z, ft[2] + np.sqrt(max(reach**2 - horiz**2, (0.3 * reach) ** 2)))
    pelvis = np.array([pel_xy[0], pel_xy[1], hip_z])
    j = np.zeros((NUM_JOINTS, 3))
    j[LHIP] = pelvis + l * hip_w
    j[RHIP] = pelvis - l * hip_w
    # Trunk frame: pitch about l (toward f), roll about f, twist about the trunk axis.
    ut = _rot(_UP, l, p.trunk_pitch)  # about +l, a positive angle tilts up toward +f
    ft = _rot(f, l, p.trunk_pitch)
    ut = _rot(ut, ft, p.trunk_roll)
    lt = cross3(ut, ft)
    ft = _rot(ft, ut, p.trunk_twist)
    lt = _rot(lt, ut, p.trunk_twist)
    j[NECK] = pelvis + ut * 0.31 * h
    sw = 0.085 * h
    j[LSHO] = j[NECK] - ut * 0.02 * h + lt * sw
    j[RSHO] = j[NECK] - ut * 0.02 * h - lt * sw
    hd = _rot(ut, lt, p.head_pitch - 0.5 * p.trunk_pitch)
    hd = _rot(hd, ut, p.head_yaw)
    j[HEAD] = j[NECK] + _unit(hd) * 0.06 * h
    for side, (s, e, w), arm in (
        (1.0, (LSHO, LELB, LWRI), p.left_arm),
        (-1.0, (RSHO, RELB, RWRI), p.right_arm),
    ):
        flex, abd, elb, edir = arm
        d = np.cos(np.deg2rad(flex)) * -ut + np.sin(np.deg2rad(flex)) * ft
        d = _unit(_rot(d, ft, side * abd))
        j[e] = j[s] + d * 0.186 * h
        g = np.cos(np.deg2rad(edir)) * ft - side * np.sin(np.deg2rad(edir)) * lt
        perp = g - np.dot(g, d) * d
        if np.linalg.norm(perp) < 1e-3:
            perp = ut - np.dot(ut, d) * d
        perp = _unit(perp)
        fd = np.cos(np.deg2rad(elb)) * d + np.sin(np.deg2rad(elb)) * perp
        j[w] = j[e] + _unit(fd) * 0.146 * h
    legs = []
    for hp, ftp in zip((j[LHIP], j[RHIP]), feet):
        legs.append(_two_bone(hp, ftp, thigh, shin, f))
    (lk, la), (rk, ra) = legs
    return PosedSkeleton(j, np.stack([lk, rk, la, ra]), h)


def _two_bone(root, end, l1, l2, bend_dir):
    d = end - root
    dist = np.linalg.norm(d)
    axis = _unit(d, -_UP)
    if dist >= l1 + l2 - 1e-6:
        return root + axis * dist * l1 / (l1 + l2), end
    a = (l1 * l1 - l2 * l2 + dist * dist) / (2 * dist)
    r = np.sqrt(max(l1 * l1 - a * a, 0.0))
    perp = _unit(bend_dir - np.dot(bend_dir, axis) * axis, [1.0, 0, 0])
    return root + axis * a + perp * r, end


def lying_skeleton(*, height: float, head_at, direction, up, top_z: float) -> PosedSkeleton:
    """A supine body (the patient) along ``direction`` (toward the feet), front facing ``up``.

    Args:
      height: body height, mm.
      head_at: (2,) room (x, y) of the top of the head, mm.
      direction: (3,) horizontal unit vector from head to feet.
      up: (3,) unit vector out of the patient's chest (room +z for a supine patient).
      top_z: height of the surface the body lies on, mm.
    """
    h = float(height)
    dvec = _unit(np.asarray(direction, np.float64))
    upv = _unit(np.asarray(up, np.float64))
    lat = cross3(upv, dvec)  # body left = body up (toward the head) x body forward
    back_z = top_z + 0.06 * h
    origin = np.array([head_at[0], head_at[1], back_z])
    along = lambda frac: origin + dvec * frac * h
    j = np.zeros((NUM_JOINTS, 3))
    j[HEAD] = along(0.09)
    j[NECK] = along(0.15)
    j[LSHO] = along(0.17) + lat * 0.085 * h
    j[RSHO] = along(0.17) - lat * 0.085 * h
    j[LHIP] = along(0.47) + lat * 0.075 * h
    j[RHIP] = along(0.47) - lat * 0.075 * h
    j[LELB] = j[LSHO] + dvec * 0.186 * h + lat * 0.02 * h - upv * 0.01 * h
    j[RELB] = j[RSHO] + dvec * 0.186 * h - lat * 0.02 * h - upv * 0.01 * h
    j[LWRI] = j[LELB] + dvec * 0.146 * h + upv * 0.02 * h
    j[RWRI] = j[RELB] + dvec * 0.146 * h + upv * 0.02 * h
    legs = np.stack(
        [
            j[LHIP] + dvec * 0.245 * h,
            j[RHIP] + dvec * 0.245 * h,
            j[LHIP] + dvec * 0.49 * h,
            j[RHIP] + dvec * 0.49 * h,
        ]
    )
    return PosedSkeleton(j, legs, h)
