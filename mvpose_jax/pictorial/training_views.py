"""Training views, and what is fitted from their annotations before the structured SVM:
mixture-type anchors (k-means of part offsets), median 3D part lengths and the neutral start."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from sklearn.cluster import KMeans

from mvpose_jax import geometry
from mvpose_jax.pictorial.candidates import depth_at
from mvpose_jax.pictorial.config import PSConfig
from mvpose_jax.pictorial.model import ROOT_CHILDREN, PSParams, init_params
from mvpose_jax.skeleton import NUM_JOINTS, PARENTS, ROOT, TREE_EDGES


@dataclasses.dataclass
class TrainView:
    """One training view.

    Attributes:
      scores: (J, h, w) detector scores in [0, 1].
      depth: (H, W) mm, 0 = no reading.
      camera: the view's camera.
      keypoints: (P, J, 3) annotated people (u, v, visibility > 0 = annotated), P may be 0.
      limb_fields: optional (E, 2, h, w) limb fields of the view (the detector's); with
        them on every view, learning fits the limb weights too.
    """

    scores: np.ndarray
    depth: np.ndarray
    camera: geometry.Camera
    keypoints: np.ndarray
    limb_fields: np.ndarray | None = None

    def __post_init__(self):
        self.scores = np.asarray(self.scores, np.float32)
        self.keypoints = np.asarray(self.keypoints, np.float64).reshape(-1, NUM_JOINTS, 3)
        if self.scores.ndim != 3 or self.scores.shape[0] != NUM_JOINTS:
            raise ValueError(
                f"TrainView.scores must be ({NUM_JOINTS}, h, w), got {self.scores.shape}"
            )
        if np.asarray(self.depth).shape != (self.camera.height, self.camera.width):
            raise ValueError(
                f"TrainView.depth {np.asarray(self.depth).shape} does not match the "
                f"camera {self.camera.height}x{self.camera.width}"
            )
        if not np.all(np.isfinite(self.scores)):
            raise ValueError("TrainView.scores contain NaN/inf")
        if self.limb_fields is not None:
            self.limb_fields = np.asarray(self.limb_fields, np.float32)
            expected = (len(TREE_EDGES), 2) + self.scores.shape[1:]
            if self.limb_fields.shape != expected or not np.all(np.isfinite(self.limb_fields)):
                raise ValueError(
                    f"TrainView.limb_fields must be finite {expected}, got {self.limb_fields.shape}"
                )


def views_have_limb_fields(views) -> bool:
    """Whether training views carry limb fields: all of them (True) or none (False).

    Raises:
      ValueError: only some of them do.
    """
    have = [v.limb_fields is not None for v in views]
    if any(have) and not all(have):
        raise ValueError(
            f"limb fields on {sum(have)} of {len(have)} views: give them on every view or on none"
        )
    return bool(have) and all(have)


def stack_cameras(cams):
    """Cameras stacked leaf-wise along a new leading axis (for vmap)."""
    return jax.tree.map(lambda *x: jnp.stack(x), *cams)


# ----------------------------------------------------------------------------- mixtures


def _kmeans(x: np.ndarray, m: int, seed: int) -> np.ndarray:
    if len(x) < m:
        raise ValueError(f"need at least num_types={m} annotated samples per part, got {len(x)}")
    km = KMeans(n_clusters=m, n_init=4, random_state=seed).fit(x)
    centres = km.cluster_centers_
    # Stable type order: by angle of the mean offset (types are then comparable across runs).
    order = np.argsort(np.arctan2(centres[:, 1], centres[:, 0]))
    return centres[order]


def _root_vector(kp: np.ndarray) -> np.ndarray:
    return np.concatenate([kp[c, :2] - kp[ROOT, :2] for c in ROOT_CHILDREN])


def fit_mixtures(keypoints: np.ndarray, num_types: int, *, seed: int = 0):
    """k-means mixture anchors from annotated people.

    Args:
      keypoints: (N, J, 3) (u, v, visibility) of N annotated people.

    Returns:
      anchors (J, m, 2) pixels (root row zeros), root_centres (m, 2 * n_root_children).
    """
    kp = np.asarray(keypoints, np.float64).reshape(-1, NUM_JOINTS, 3)
    vis = kp[..., 2] > 0
    anchors = np.zeros((NUM_JOINTS, num_types, 2))
    for c in range(NUM_JOINTS):
        p = PARENTS[c]
        if p < 0:
            continue
        both = vis[:, c] & vis[:, p]
        anchors[c] = _kmeans(kp[both, c, :2] - kp[both, p, :2], num_types, seed)
    full = vis[:, ROOT] & np.all(vis[:, list(ROOT_CHILDREN)], axis=1)
    root = _kmeans(
        np.stack([_root_vector(k) for k in kp[full]])
        if full.any()
        else np.zeros((0, 2 * len(ROOT_CHILDREN))),
        num_types,
        seed,
    )
    return anchors.astype(np.float32), root.astype(np.float32)


def assign_types(
    keypoints: np.ndarray, anchors: np.ndarray, root_centres: np.ndarray
) -> np.ndarray:
    """Mixture type of every annotated joint: (N, J) int, -1 where it is latent."""
    kp = np.asarray(keypoints, np.float64).reshape(-1, NUM_JOINTS, 3)
    vis = kp[..., 2] > 0
    types = np.full(kp.shape[:2], -1, np.int64)
    anchors = np.asarray(anchors, np.float64)
    root_centres = np.asarray(root_centres, np.float64)
    for c in range(NUM_JOINTS):
        p = PARENTS[c]
        if p < 0:
            continue
        off = kp[:, c, :2] - kp[:, p, :2]
        d = np.linalg.norm(off[:, None] - anchors[c][None], axis=-1)
        types[:, c] = np.where(vis[:, c] & vis[:, p], np.argmin(d, axis=1), -1)
    for n in range(len(kp)):
        if not vis[n, ROOT]:
            continue
        dims = []
        for i, c in enumerate(ROOT_CHILDREN):
            if vis[n, c]:
                dims += [2 * i, 2 * i + 1]
        if not dims:
            continue
        vec = _root_vector(kp[n])[dims]
        d = np.linalg.norm(root_centres[:, dims] - vec[None], axis=1)
        types[n, ROOT] = int(np.argmin(d))
    return types


# ----------------------------------------------------------------------------- initialisation


def initial_params(views: list[TrainView], config: PSConfig, *, seed: int = 0) -> PSParams:
    """Neutral start with k-means mixture anchors and median 3D part lengths of ``views``."""
    kps = [kp for v in views for kp in v.keypoints]
    if not kps:
        raise ValueError("initial_params: the training views have no annotated person")
    kps = np.stack(kps)
    anchors, root_centres = fit_mixtures(kps, config.num_types, seed=seed)
    lengths = part_lengths(views, config)
    return init_params(config, anchors, root_centres, lengths)


def _lengths_of_view(depth, camera, uv, config):
    z = depth_at(depth, uv, config)
    return geometry.backproject(camera, uv, z), z


_lengths_jit = jax.jit(_lengths_of_view, static_argnames=("config",))


def part_lengths(views: list[TrainView], config: PSConfig) -> np.ndarray:
    """(J,) median 3D length (metres) of each part to its parent, from annotated joints
    back-projected with the depth read like the candidates' (root entry 0)."""
    samples = [[] for _ in range(NUM_JOINTS)]
    with_people = [v for v in views if len(v.keypoints)]
    if not with_people:
        return np.zeros(NUM_JOINTS, np.float32)
    kps = np.concatenate([v.keypoints for v in with_people])
    owner = np.concatenate([np.full(len(v.keypoints), i) for i, v in enumerate(with_people)])
    depth = jnp.asarray(np.stack([np.asarray(with_people[i].depth, np.float32) for i in owner]))
    cams = stack_cameras([with_people[i].camera for i in owner])
    uv = jnp.asarray(kps[..., :2], jnp.float32)
    xyz, z = jax.device_get(jax.vmap(_lengths_jit, (0, 0, 0, None))(depth, cams, uv, config))
    ok = (kps[..., 2] > 0) & (z > 0)
    for c in range(NUM_JOINTS):
        p = PARENTS[c]
        if p < 0:
            continue
        both = ok[:, c] & ok[:, p]
        samples[c] += list(np.linalg.norm(xyz[both, c] - xyz[both, p], axis=-1) / 1000.0)
    return np.array([np.median(s) if s else 0.0 for s in samples], np.float32)
