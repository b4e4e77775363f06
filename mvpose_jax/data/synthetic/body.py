"""A renderable body built from a 10-joint upper-body skeleton (room frame, mm, z up)."""

from __future__ import annotations

import dataclasses

import numpy as np

from mvpose_jax.data.synthetic.primitives import (
    Primitives,
    capsule,
    cross3,
    ellipsoid,
    stack_primitives,
)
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

#: part codes of the id maps (0 is reserved for scenery without a finer code).
PARTS: dict[str, int] = {
    "head": 1,
    "cap": 2,
    "mask": 3,
    "neck": 4,
    "torso": 5,
    "shoulders": 6,
    "pelvis": 7,
    "upper_arm": 8,
    "forearm": 9,
    "hand": 10,
    "thigh": 11,
    "shin": 12,
    "foot": 13,
    "skirt": 14,
}

_UP = np.array([0.0, 0.0, 1.0])


@dataclasses.dataclass
class Appearance:
    """Colours (linear RGB in [0, 1]) and clothing of one person."""

    gown: np.ndarray
    trousers: np.ndarray
    cap: np.ndarray
    skin: np.ndarray
    gloves: np.ndarray
    shoes: np.ndarray
    mask: np.ndarray | None
    sterile_gown: bool
    long_sleeves: bool
    texture_amp: float = 0.08


def _unit(v, fallback=_UP):
    n = np.linalg.norm(v)
    return v / n if n > 1e-9 else np.asarray(fallback, np.float64)


def _body_frame(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(forward, left, trunk_up) unit vectors of a skeleton (10, 3), room frame."""
    hip_c = (joints[LHIP] + joints[RHIP]) / 2
    sho_c = (joints[LSHO] + joints[RSHO]) / 2
    up = _unit(sho_c - hip_c)
    left = joints[LSHO] - joints[RSHO] + joints[LHIP] - joints[RHIP]
    left = _unit(left - np.dot(left, up) * up, cross3(up, [1.0, 0, 0]))
    forward = cross3(left, up)
    return forward, left, up


def estimate_height(joints: np.ndarray) -> float:
    """Body height (mm) estimated from torso length and shoulder width, clipped to 1.45–2.05 m."""
    hip_c = (joints[LHIP] + joints[RHIP]) / 2
    torso = np.linalg.norm(joints[NECK] - hip_c)
    width = np.linalg.norm(joints[LSHO] - joints[RSHO])
    est = 0.6 * torso / 0.31 + 0.4 * width / 0.17
    return float(np.clip(est, 1450.0, 2050.0))


def check_skeleton(joints, what: str = "skeleton") -> np.ndarray:
    """Validates a (10, 3) skeleton: finite, no coincident torso joints."""
    joints = np.asarray(joints, np.float64)
    if joints.shape != (NUM_JOINTS, 3):
        raise ValueError(f"{what}: expected ({NUM_JOINTS}, 3) joints, got {joints.shape}")
    bad = ~np.all(np.isfinite(joints), axis=1)
    if np.any(bad):
        raise ValueError(
            f"{what}: joints {np.nonzero(bad)[0].tolist()} are missing (non-finite); "
            "fill them with fill_missing_joints first"
        )
    if (
        np.linalg.norm(joints[LSHO] - joints[RSHO]) < 20
        or np.linalg.norm((joints[LHIP] + joints[RHIP]) / 2 - joints[NECK]) < 50
    ):
        raise ValueError(f"{what}: degenerate torso (shoulders or neck/hips coincide)")
    return joints


def fill_missing_joints(joints, valid) -> tuple[np.ndarray, np.ndarray]:
    """Fills missing joints of a skeleton with plausible positions and flags them.

    The torso must be recoverable: at least two of {neck, left/right shoulder, left/right
    hip} plus one hip or two shoulders. Rules (H from :func:`estimate_height` of the
    available torso, or 1.75 m): a missing shoulder/hip mirrors its partner through the
    body's mid-plane; a missing neck is the shoulder mid-point raised 0.02 H; a missing head
    is 0.06 H above the neck along the trunk; a missing elbow/wrist hangs below its parent
    (upper arm 0.186 H, forearm 0.146 H).

    Args:
      joints: (10, 3) room-frame mm; values of missing joints are ignored.
      valid: (10,) bool.

    Returns:
      (joints (10, 3) all finite, filled (10,) bool = the joints that were filled).

    Raises:
      ValueError: when too few joints remain to place a torso.
    """
    j = np.array(joints, np.float64).reshape(NUM_JOINTS, 3)
    valid = np.asarray(valid, bool).reshape(NUM_JOINTS) & np.all(np.isfinite(j), axis=1)
    filled = ~valid
    if not filled.any():
        return j, filled
    torso = [NECK, LSHO, RSHO, LHIP, RHIP]
    have = {k for k in torso if valid[k]}
    if (
        len(have) < 2
        or not ({LHIP, RHIP} & have or {LSHO, RSHO} <= have)
        or not ({LSHO, RSHO, NECK} & have)
    ):
        raise ValueError(
            f"fill_missing_joints: too few torso joints to fill the skeleton "
            f"(valid: {np.nonzero(valid)[0].tolist()})"
        )
    h = 1750.0
    _mirror_partners(j, valid, have, h)
    _fill_missing_pairs(j, valid, h)
    h = estimate_height(np.where(valid[:, None], j, 0.0)) if valid[NECK] else h
    _fill_head_and_arms(j, valid, h)
    return j, filled


def _mid_plane(j: np.ndarray, have: set[int]):
    """(point, lateral unit normal) of the body's mid-plane from a pair of shoulders or hips
    both in ``have``, else (None, None)."""
    if LSHO in have and RSHO in have:
        return (j[LSHO] + j[RSHO]) / 2, _unit(j[LSHO] - j[RSHO])
    if LHIP in have and RHIP in have:
        return (j[LHIP] + j[RHIP]) / 2, _unit(j[LHIP] - j[RHIP])
    return None, None


def _mirror_partners(j: np.ndarray, valid: np.ndarray, have: set[int], h: float) -> None:
    """Places a missing shoulder (hip) whose partner is there by mirroring the partner
    through the body's mid-plane (in place; ``have``: the torso joints given)."""
    for a, b in ((LSHO, RSHO), (LHIP, RHIP)):
        if valid[a] != valid[b]:
            src, dst = (a, b) if valid[a] else (b, a)
            centre, lat = _mid_plane(j, have)
            if centre is None:
                # Use the partner pair's lateral direction, the neck as the mid-plane point.
                other = (LHIP, RHIP) if a == LSHO else (LSHO, RSHO)
                if valid[other[0]] and valid[other[1]]:
                    lat = _unit(j[other[0]] - j[other[1]])
                    pair_mid = (j[other[0]] + j[other[1]]) / 2
                    centre = j[NECK] if valid[NECK] and a == LSHO else pair_mid
                else:
                    lat = np.array([1.0, 0.0, 0.0])
                    centre = j[NECK] if valid[NECK] else j[src]
            off = np.dot(j[src] - centre, lat)
            j[dst] = j[src] - 2 * off * lat
            if abs(off) < 30:
                j[dst] = j[src] - (0.17 * h / 2 * 2) * lat * (1 if src in (LSHO, LHIP) else -1)
            valid[dst] = True


def _fill_missing_pairs(j: np.ndarray, valid: np.ndarray, h: float) -> None:
    """Places both shoulders from the hips (and the neck), or both hips from the shoulders,
    when the whole pair is missing (in place)."""
    up = _UP
    if not valid[LSHO] and not valid[RSHO]:
        hip_c = (j[LHIP] + j[RHIP]) / 2
        lat = _unit(j[LHIP] - j[RHIP])
        top = j[NECK] if valid[NECK] else hip_c + 0.31 * h * up
        j[LSHO] = top - 0.02 * h * up + 0.085 * h * lat
        j[RSHO] = top - 0.02 * h * up - 0.085 * h * lat
        valid[LSHO] = valid[RSHO] = True
    if not valid[LHIP] and not valid[RHIP]:
        sho_c = (j[LSHO] + j[RSHO]) / 2
        lat = _unit(j[LSHO] - j[RSHO])
        j[LHIP] = sho_c - 0.29 * h * up + 0.075 * h * lat
        j[RHIP] = sho_c - 0.29 * h * up - 0.075 * h * lat
        valid[LHIP] = valid[RHIP] = True


def _fill_head_and_arms(j: np.ndarray, valid: np.ndarray, h: float) -> None:
    """Places a missing neck and head along the trunk and missing elbows and wrists hanging
    below their parents (in place; the torso is complete)."""
    hip_c = (j[LHIP] + j[RHIP]) / 2
    sho_c = (j[LSHO] + j[RSHO]) / 2
    trunk_up = _unit(sho_c - hip_c)
    if not valid[NECK]:
        j[NECK] = sho_c + 0.02 * h * trunk_up
        valid[NECK] = True
    if not valid[HEAD]:
        j[HEAD] = j[NECK] + 0.06 * h * trunk_up
        valid[HEAD] = True
    for parent, child, length in (
        (LSHO, LELB, 0.186),
        (RSHO, RELB, 0.186),
        (LELB, LWRI, 0.146),
        (RELB, RWRI, 0.146),
    ):
        if not valid[child]:
            j[child] = j[parent] - length * h * _UP
            valid[child] = True


def generate_legs(joints: np.ndarray, floor_z: float, height: float | None = None) -> np.ndarray:
    """Knees and ankles (4, 3) = (l_knee, r_knee, l_ankle, r_ankle) reaching the floor.

    Feet stand below the hips, slightly apart; the knees bend forward by two-bone inverse
    kinematics when the hips are lower than a straight leg, and the leg stretches when they
    are higher.
    """
    h = estimate_height(joints) if height is None else height
    forward, left, _ = _body_frame(joints)
    fwd = _unit(forward - np.dot(forward, _UP) * _UP, [1.0, 0, 0])
    lat = _unit(cross3(_UP, fwd))
    thigh, shin, ankle_h = 0.245 * h, 0.246 * h, 0.039 * h
    out = []
    for hip, side in ((joints[LHIP], 1.0), (joints[RHIP], -1.0)):
        foot = hip.copy()
        foot[2] = floor_z + ankle_h
        foot = foot + side * 0.015 * h * lat
        out.append(_two_bone(hip, foot, thigh, shin, fwd))
    (lk, la), (rk, ra) = out
    return np.stack([lk, rk, la, ra])


def _two_bone(root, end, l1, l2, bend_dir):
    """Knee position for a hip → ankle chain of lengths l1, l2, bending toward ``bend_dir``."""
    d = end - root
    dist = np.linalg.norm(d)
    axis = _unit(d, -_UP)
    if dist >= l1 + l2 - 1e-6:
        return root + axis * dist * l1 / (l1 + l2), end
    a = (l1 * l1 - l2 * l2 + dist * dist) / (2 * dist)
    r = np.sqrt(max(l1 * l1 - a * a, 0.0))
    perp = _unit(bend_dir - np.dot(bend_dir, axis) * axis, [1.0, 0, 0])
    return root + axis * a + perp * r, end


def _head_geometry(joints: np.ndarray, height: float):
    """(centre (3,), rotation (3, 3), radii (3,)) of the head ellipsoid.

    As in MVOR, the head keypoint sits about 0.06 H above the neck (H the body height),
    inside the lower half of the head; the ellipsoid's centre is 0.03 H further along the
    neck → head direction, and its top is the "head top" point written as the 12th 3D
    keypoint (:func:`extra_points`).
    """
    forward, left, up = _body_frame(joints)
    hd = _unit(joints[HEAD] - joints[NECK], up)
    fwd = _unit(forward - np.dot(forward, hd) * hd, cross3(left, hd))
    lat = cross3(hd, fwd)
    rot = np.stack([lat, fwd, hd], axis=1)
    radii = np.array([0.044, 0.052, 0.064]) * height
    centre = joints[HEAD] + 0.03 * height * hd
    return centre, rot, radii


def extra_points(joints: np.ndarray, height: float | None = None) -> np.ndarray:
    """The two extra 3D keypoints written after the 10 joints: (hip centre, head top), (2, 3)."""
    h = estimate_height(joints) if height is None else height
    centre, rot, radii = _head_geometry(joints, h)
    return np.stack([(joints[LHIP] + joints[RHIP]) / 2, centre + rot[:, 2] * radii[2]])


def build_body(
    joints,
    appearance: Appearance,
    *,
    instance: int,
    floor_z: float,
    height: float | None = None,
    legs: np.ndarray | None = None,
    lying: bool = False,
) -> Primitives:
    """Primitives of one person.

    Capsules, ellipsoids and elliptic capsules whose radii scale with the body height: head
    with a surgical cap and an optional mask, neck, shoulder bar, torso, pelvis, upper arms,
    forearms, gloved hands, thighs, shins, shoes, and for a sterile gown a thick skirt-like
    lower part. Legs come from ``legs`` (the pose sampler's knees and ankles) or are
    generated down to the floor from the hips, so any skeleton renders, MVOR's included.

    Args:
      joints: (10, 3) room-frame skeleton, mm (all finite; see :func:`fill_missing_joints`).
      appearance: colours and clothing.
      instance: instance id (>= 1) stored on every primitive.
      floor_z: floor height, mm (used when ``legs`` is None).
      height: body height, mm; estimated from the skeleton when None.
      legs: (4, 3) knees and ankles (l_knee, r_knee, l_ankle, r_ankle); generated down to
        the floor when None.
      lying: a lying body (the patient): feet are not put on the floor and ``legs`` must be
        given.

    Returns:
      :class:`Primitives` with ``instance`` and :data:`PARTS` codes.
    """
    j = check_skeleton(joints)
    h = estimate_height(j) if height is None else float(height)
    if not 1000.0 <= h <= 2300.0:
        raise ValueError(f"build_body: implausible body height {h:.0f} mm")
    if legs is None:
        if lying:
            raise ValueError("build_body: a lying body needs explicit legs")
        legs = generate_legs(j, floor_z, h)
    legs = np.asarray(legs, np.float64)
    if legs.shape != (4, 3) or not np.all(np.isfinite(legs)):
        raise ValueError(f"build_body: legs must be finite (4, 3), got {legs.shape}")
    ap = appearance
    tex = (ap.texture_amp, 60.0)
    _, left, up = _body_frame(j)
    lat = _unit(left - np.dot(left, up) * up)
    frame = _Trunk(
        h=h,
        up=up,
        lat=lat,
        fwd=cross3(lat, up),
        hip_c=(j[LHIP] + j[RHIP]) / 2,
        sho_c=(j[LSHO] + j[RSHO]) / 2,
        half_w=max(np.linalg.norm(j[LSHO] - j[RSHO]), np.linalg.norm(j[LHIP] - j[RHIP])) / 2,
        pel_lat=_unit(j[LHIP] - j[RHIP]),
        gown_extra=0.012 * h if ap.sterile_gown else 0.004 * h,
    )
    items = (
        _head_items(j, frame, ap, tex)
        + _torso_items(j, frame, ap, tex)
        + _arm_items(j, frame, ap, tex)
        + _leg_items(j, legs, frame, ap, tex, lying)
    )
    if ap.sterile_gown and not lying:
        items += _skirt_items(legs, frame, ap, tex)
    return stack_primitives(items, instance=instance)


@dataclasses.dataclass(frozen=True)
class _Trunk:
    """The body size and trunk geometry the parts of :func:`build_body` are placed by."""

    h: float  # body height, mm
    up: np.ndarray  # trunk up (hips -> shoulders)
    lat: np.ndarray  # left, orthogonal to ``up``
    fwd: np.ndarray  # forward, completing (lat, fwd, up)
    hip_c: np.ndarray  # hip centre
    sho_c: np.ndarray  # shoulder centre
    half_w: float  # half the larger of shoulder and hip widths
    pel_lat: np.ndarray  # right hip -> left hip
    gown_extra: float  # thickness the gown adds, mm


def _part(d: dict, part: str, color, texture, ir: float = 0.0) -> dict:
    """A primitive dict with its colour, :data:`PARTS` code, texture and IR dropout."""
    d.update(albedo=np.asarray(color), part=PARTS[part], texture=texture, ir_dropout=ir)
    return d


def _head_items(j, b: _Trunk, ap: Appearance, tex) -> list[dict]:
    """Head, cap, optional mask and neck."""
    h, up = b.h, b.up
    hc, hrot, hr = _head_geometry(j, h)
    items = [_part(ellipsoid(hc, hrot, hr), "head", ap.skin, (0.03, 40.0))]
    cap_c = hc + hrot[:, 2] * 0.3 * hr[2] - hrot[:, 1] * 0.05 * hr[1]
    items.append(
        _part(ellipsoid(cap_c, hrot, hr * np.array([1.07, 1.07, 0.78])), "cap", ap.cap, tex)
    )
    if ap.mask is not None:
        mc = hc + hrot[:, 1] * 0.72 * hr[1] - hrot[:, 2] * 0.3 * hr[2]
        items.append(
            _part(ellipsoid(mc, hrot, hr * np.array([0.78, 0.4, 0.42])), "mask", ap.mask, tex)
        )
    items.append(
        _part(
            capsule(j[NECK] - 0.01 * h * up, hc - hrot[:, 2] * 0.4 * hr[2], 0.028 * h),
            "neck",
            ap.skin,
            (0.03, 40.0),
        )
    )
    return items


def _torso_items(j, b: _Trunk, ap: Appearance, tex) -> list[dict]:
    """Torso (an elliptic capsule between hips and shoulders), shoulder bar and pelvis."""
    h, up, ge = b.h, b.up, b.gown_extra
    rot = np.stack([b.lat, b.fwd, up], axis=1)
    depth_r = 0.062 * h + ge
    top = b.sho_c - 0.035 * h * up
    bottom = b.hip_c + 0.02 * h * up
    length = np.linalg.norm(top - bottom)
    sx, sy, sz = b.half_w * 0.92 + ge, depth_r, depth_r
    torso = dict(
        kind=0,
        center=(top + bottom) / 2,
        rotation=rot,
        scale=np.array([sx, sy, sz]),
        half_length=max(length / 2 / sz, 0.0),
    )
    items = [_part(torso, "torso", ap.gown, tex)]
    items.append(_part(capsule(j[LSHO], j[RSHO], 0.032 * h + ge), "shoulders", ap.gown, tex))
    pel_lat = b.pel_lat
    pel_up = _unit(up - np.dot(up, pel_lat) * pel_lat)
    prot = np.stack([pel_lat, cross3(pel_up, pel_lat), pel_up], axis=1)
    lower = ap.gown if ap.sterile_gown else ap.trousers
    radii = np.array([b.half_w * 0.95 + ge, 0.06 * h + ge, 0.06 * h])
    items.append(_part(ellipsoid(b.hip_c, prot, radii), "pelvis", lower, tex))
    return items


def _arm_items(j, b: _Trunk, ap: Appearance, tex) -> list[dict]:
    """Upper arms, forearms and gloved hands, left then right."""
    h, up, lat, ge = b.h, b.up, b.lat, b.gown_extra
    sleeve = ap.gown
    fore = ap.gown if ap.long_sleeves else ap.skin
    items = []
    for s, e, w_ in ((LSHO, LELB, LWRI), (RSHO, RELB, RWRI)):
        items.append(_part(capsule(j[s], j[e], 0.026 * h + 0.5 * ge), "upper_arm", sleeve, tex))
        items.append(
            _part(
                capsule(j[e], j[w_], 0.02 * h + (0.4 * ge if ap.long_sleeves else 0.0)),
                "forearm",
                fore,
                tex,
            )
        )
        hand_dir = _unit(j[w_] - j[e], -up)
        hand_len = 0.1 * h
        hrot2 = np.stack(
            [
                _unit(cross3(hand_dir, up), lat),
                cross3(hand_dir, _unit(cross3(hand_dir, up), lat)),
                hand_dir,
            ],
            1,
        )
        hand = ellipsoid(
            j[w_] + hand_dir * 0.4 * hand_len,
            hrot2,
            np.array([0.026 * h, 0.013 * h, 0.5 * hand_len]),
        )
        items.append(_part(hand, "hand", ap.gloves, (0.02, 30.0)))
    return items


def _leg_items(j, legs, b: _Trunk, ap: Appearance, tex, lying: bool) -> list[dict]:
    """Thighs, shins and shoes, left then right (the feet of a lying body point up)."""
    h, lat = b.h, b.lat
    lk, rk, la, ra = legs
    items = []
    for hip, knee, ankle in ((j[LHIP], lk, la), (j[RHIP], rk, ra)):
        hip_in = hip + (b.hip_c - hip) * 0.3
        items.append(_part(capsule(hip_in, knee, 0.034 * h), "thigh", ap.trousers, tex))
        items.append(_part(capsule(knee, ankle, 0.026 * h), "shin", ap.trousers, tex))
        if lying:
            foot_dir = np.array([0.0, 0.0, 1.0])
        else:
            foot_dir = _unit(b.fwd - np.dot(b.fwd, _UP) * _UP, [1.0, 0, 0])
        fc = ankle + foot_dir * 0.045 * h - (0 if lying else 1) * 0.02 * h * _UP
        frot = np.stack(
            [
                _unit(cross3(foot_dir, _UP), lat),
                cross3(foot_dir, _unit(cross3(foot_dir, _UP), lat)),
                foot_dir,
            ],
            1,
        )
        foot = ellipsoid(fc, frot, np.array([0.028 * h, 0.022 * h, 0.07 * h]))
        items.append(_part(foot, "foot", ap.shoes, (0.02, 30.0), ir=0.2))
    return items


def _skirt_items(legs, b: _Trunk, ap: Appearance, tex) -> list[dict]:
    """The thick skirt-like lower part of a sterile gown, from the hips to the knees."""
    h, up, pel_lat, ge = b.h, b.up, b.pel_lat, b.gown_extra
    lk, rk, _, _ = legs
    knee_c = (lk + rk) / 2
    skirt_top = b.hip_c - 0.02 * h * up
    skirt_bot = knee_c - 0.03 * h * _UP
    sdir = _unit(skirt_top - skirt_bot)
    slat = _unit(pel_lat - np.dot(pel_lat, sdir) * sdir)
    srot = np.stack([slat, cross3(sdir, slat), sdir], axis=1)
    rr = np.array([b.half_w * 0.95 + ge, 0.07 * h + ge, 0.07 * h])
    sl = np.linalg.norm(skirt_top - skirt_bot)
    skirt = dict(
        kind=0,
        center=(skirt_top + skirt_bot) / 2,
        rotation=srot,
        scale=rr,
        half_length=max(sl / 2 / rr[2] - 0.5, 0.0),
    )
    return [_part(skirt, "skirt", ap.gown, tex)]
