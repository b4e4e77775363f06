"""A small analytic multi-view RGB-D scene for the refinement's tests, benchmark and demos."""

from __future__ import annotations

import dataclasses

import numpy as np

from mvpose_jax import geometry
from mvpose_jax.detector.inputs import CELL_OFFSET
from mvpose_jax.skeleton import NUM_JOINTS

#: a standing upper body (room frame, mm, facing +y), joint order of skeleton.JOINT_NAMES.
_TEMPLATE_MM = np.array(
    [
        [0.0, 0.0, 1700.0],  # head
        [0.0, 0.0, 1480.0],  # neck
        [-190.0, 0.0, 1450.0],  # left shoulder
        [190.0, 0.0, 1450.0],  # right shoulder
        [-120.0, 0.0, 960.0],  # left hip
        [120.0, 0.0, 960.0],  # right hip
        [-260.0, 60.0, 1180.0],  # left elbow
        [260.0, 60.0, 1180.0],  # right elbow
        [-250.0, 250.0, 1000.0],  # left wrist
        [250.0, 250.0, 1000.0],  # right wrist
    ]
)


@dataclasses.dataclass
class ToyScene:
    """Attributes: rig; people (P, J, 3) room mm; scores (V, J, h, w); depth (V, H, W) uint16."""

    rig: geometry.Rig
    people: np.ndarray
    scores: np.ndarray
    depth: np.ndarray


def _toy_rig(width: int = 640, height: int = 480, focal: float = 525.0) -> geometry.Rig:
    """Three cameras at 2.8 m height around the room centre, looking at (0, 0, 1.1 m)."""
    eyes = [(-2500.0, -2500.0, 2800.0), (2500.0, -2500.0, 2800.0), (0.0, 3200.0, 2800.0)]
    cams = [
        geometry.make_camera(
            (focal, focal),
            (width / 2 - 0.5, height / 2 - 0.5),
            geometry.look_at(e, (0.0, 0.0, 1100.0)),
            width=width,
            height=height,
        )
        for e in eyes
    ]
    return geometry.make_rig(cams)


def _toy_people(num_people: int, seed: int, min_separation_mm: float = 1000.0) -> np.ndarray:
    """(P, J, 3) template skeletons rotated about z and placed in a 3 m x 3 m area.

    Necks are at least ``min_separation_mm`` apart (rejection sampling).
    """
    rng = np.random.default_rng(seed)
    out = []
    placed = []
    for _ in range(num_people):
        th = rng.uniform(-np.pi, np.pi)
        R = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
        for _ in range(1000):
            t = np.array([rng.uniform(-1500, 1500), rng.uniform(-1500, 1500), 0.0])
            if all(np.linalg.norm(t - q) >= min_separation_mm for q in placed):
                break
        else:
            raise ValueError(
                f"toy_people: cannot place {num_people} people "
                f"{min_separation_mm} mm apart in 3 m x 3 m"
            )
        placed.append(t)
        jitter = rng.normal(0, 20.0, (NUM_JOINTS, 3))
        out.append(_TEMPLATE_MM @ R.T + t + jitter)
    return np.stack(out) if out else np.zeros((0, NUM_JOINTS, 3))


def _render_depth(rig: geometry.Rig, people: np.ndarray, radius_mm: float = 80.0) -> np.ndarray:
    """(V, H, W) uint16 mm: spheres at the joints, the floor z = 0 and walls at |x|, |y| = 4 m."""
    H, W = rig.image_size
    vv, uu = np.meshgrid(
        np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64), indexing="ij"
    )
    out = np.zeros((rig.num_views, H, W), np.uint16)
    for v in range(rig.num_views):
        cam = rig.camera(v)
        f = np.asarray(cam.focal, np.float64)
        c = np.asarray(cam.principal, np.float64)
        T = np.asarray(cam.cam_from_world, np.float64)
        R, t = T[:3, :3], T[:3, 3]
        d_cam = np.stack([(uu - c[0]) / f[0], (vv - c[1]) / f[1], np.ones_like(uu)], -1)
        d_world = d_cam @ R  # rows: R^T d
        o = -R.T @ t
        best = np.full((H, W), np.inf)  # ray parameter s, z_cam = s for d_cam with z = 1
        for axis, level in ((2, 0.0), (0, 4000.0), (0, -4000.0), (1, 4000.0), (1, -4000.0)):
            den = d_world[..., axis]
            with np.errstate(divide="ignore", invalid="ignore"):
                s = (level - o[axis]) / den
            best = np.where((s > 0) & np.isfinite(s), np.minimum(best, s), best)
        for P in people.reshape(-1, 3):
            oc = o - P
            a = np.sum(d_world * d_world, -1)
            b = 2 * d_world @ oc
            cc = oc @ oc - radius_mm**2
            disc = b * b - 4 * a * cc
            s = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
            best = np.where((disc > 0) & (s > 0), np.minimum(best, s), best)
        out[v] = np.where(np.isfinite(best), np.clip(np.round(best), 0, 65535), 0).astype(np.uint16)
    return out


def render_scores(
    rig: geometry.Rig,
    people: np.ndarray,
    stride: int = 8,
    offset: float = CELL_OFFSET,
    sigma_cells: float = 1.0,
) -> np.ndarray:
    """(V, J, h, w) float32 Gaussian blobs (peak 1) at every joint's projection."""
    H, W = rig.image_size
    h, w = H // stride, W // stride
    rr, cc = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    out = np.zeros((rig.num_views, NUM_JOINTS, h, w), np.float32)
    for v in range(rig.num_views):
        cam = rig.camera(v)
        for P in people:
            uv, z = geometry.project(cam, np.asarray(P, np.float32))
            uv = np.asarray(uv)
            for j in range(NUM_JOINTS):
                if z[j] <= 0:
                    continue
                cx, cy = (uv[j, 0] - offset) / stride, (uv[j, 1] - offset) / stride
                g = np.exp(-((cc - cx) ** 2 + (rr - cy) ** 2) / (2 * sigma_cells**2))
                out[v, j] = np.maximum(out[v, j], g)
    return out


def make_toy_scene(
    num_people: int = 2, seed: int = 0, width: int = 640, height: int = 480, stride: int = 8
) -> ToyScene:
    """A whole :class:`ToyScene` (deterministic for a seed)."""
    rig = _toy_rig(width, height, focal=525.0 * width / 640)
    people = _toy_people(num_people, seed)
    return ToyScene(rig, people, render_scores(rig, people, stride), _render_depth(rig, people))
