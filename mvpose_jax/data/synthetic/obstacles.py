"""Interpenetration tests between groups of primitives (inscribed spheres and exact boxes)."""

from __future__ import annotations

import numpy as np

from mvpose_jax.data.synthetic.primitives import BOX, Primitives

__all__ = ["Obstacles"]


def _obstacle_spheres(prims: Primitives) -> np.ndarray:
    """Inner spheres (K, 4) = (x, y, z, r) approximating the capsule-type primitives."""
    idx = np.nonzero(prims.kind != BOX)[0]
    if idx.size == 0:
        return np.zeros((0, 4))
    r = prims.scale[idx].min(axis=1)
    sz = prims.scale[idx, 2]
    half = np.maximum(prims.half_length[idx] * sz + sz - r, 0.0)
    n = np.ceil(2 * half / np.maximum(r, 1.0)).astype(int) + 1
    rep = np.repeat(np.arange(idx.size), n)
    start = np.repeat(np.cumsum(n) - n, n)
    frac = np.where(n[rep] > 1, (np.arange(rep.size) - start) / np.maximum(n[rep] - 1, 1), 0.5)
    s = (2 * frac - 1) * half[rep]
    centres = prims.center[idx][rep] + prims.rotation[idx][rep][:, :, 2] * s[:, None]
    return np.concatenate([centres, r[rep][:, None]], axis=1)


def _sphere_box_overlap(spheres: np.ndarray, boxes, margin: float = 0.0) -> bool:
    """Whether any sphere (K, 4) comes within ``margin`` of any box (centre, rotation, half)."""
    centre, rot, half = boxes
    if len(spheres) == 0 or len(centre) == 0:
        return False
    local = np.einsum("bnj,bjk->bnk", spheres[None, :, :3] - centre[:, None, :], rot)
    q = np.clip(local, -half[:, None, :], half[:, None, :])
    return bool(np.any(np.linalg.norm(local - q, axis=-1) < spheres[None, :, 3] + margin))


def _spheres_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> bool:
    if len(a) == 0 or len(b) == 0:
        return False
    # Keep only the spheres of b near a's bounding box before the pairwise test.
    reach = a[:, 3].max() + b[:, 3].max() + margin
    lo, hi = a[:, :3].min(0) - reach, a[:, :3].max(0) + reach
    b = b[np.all((b[:, :3] >= lo) & (b[:, :3] <= hi), axis=1)]
    if len(b) == 0:
        return False
    d2 = ((a[:, None, :3] - b[None, :, :3]) ** 2).sum(-1)
    return bool(np.any(d2 < (a[:, None, 3] + b[None, :, 3] + margin) ** 2))


def _boxes(prims: Primitives):
    m = prims.kind == BOX
    return prims.center[m], prims.rotation[m], prims.scale[m]


class Obstacles:
    """Accumulated obstacles (inner spheres and exact boxes) for interpenetration tests."""

    def __init__(self, items: list[Primitives] = ()):
        self.spheres = np.zeros((0, 4))
        self.boxes = (np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3)))
        for p in items:
            self.add(p)

    def add(self, prims: Primitives) -> None:
        self.spheres = np.concatenate([self.spheres, _obstacle_spheres(prims)])
        self.boxes = tuple(np.concatenate([a, b]) for a, b in zip(self.boxes, _boxes(prims)))

    def hit_by(self, prims: Primitives, margin: float = 10.0) -> bool:
        """Whether ``prims`` interpenetrate the obstacles.

        Capsules and ellipsoids are approximated by chains of inscribed spheres and boxes are
        exact, so a reported contact is real and thin overlaps of surfaces may go unreported.
        """
        mine = _obstacle_spheres(prims)
        return (
            _spheres_overlap(mine, self.spheres, margin)
            or _sphere_box_overlap(mine, self.boxes, margin)
            or _sphere_box_overlap(self.spheres, _boxes(prims), margin)
        )
