"""Cross-view fusion of single-view 3D skeletons (paper Section 3.3.1)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from mvpose_jax.skeleton import FLIP_PERM, HEAD, JOINT_NAMES, LSHO, NECK, NUM_JOINTS, RSHO

#: a skeleton whose valid coordinates are all smaller than this (in magnitude) is in metres.
_METRES_SUSPECT_MM = 10.0


@dataclasses.dataclass(frozen=True)
class FusedSkeleton:
    """A skeleton supported by one or more views.

    Attributes:
      joints: (J, 3) float64, room frame, mm; zeros where ``valid`` is False.
      valid: (J,) bool.
      score: the highest score of the supporting skeletons.
      views: sorted tuple of the supporting views.
      num_support: ``len(views)``.
      members: the supporting input skeletons as (view, index in that view's list).
      flipped: per member, True when its side labels were exchanged to match ``joints``.
      joint_support: (J,) int, how many supporting skeletons had each joint.
    """

    joints: np.ndarray
    valid: np.ndarray
    score: float
    views: tuple[int, ...]
    num_support: int
    members: tuple[tuple[int, int], ...] = ()
    flipped: tuple[bool, ...] = ()
    joint_support: np.ndarray | None = None


@dataclasses.dataclass
class FuseStats:
    """Counts of what :func:`fuse_with_stats` did with its input."""

    num_input: int = 0
    num_empty_views: int = 0
    num_dropped_no_joints: int = 0
    num_dropped_out_of_bounds: int = 0
    num_without_head_or_neck: int = 0
    num_merges: int = 0
    num_output: int = 0


@dataclasses.dataclass
class _Member:
    key: tuple[int, int]
    views: frozenset
    joints: np.ndarray  # (J, 3) with invalid joints zeroed
    valid: np.ndarray  # (J,) bool
    score: float
    joint_scores: np.ndarray = None  # (J,) per-joint evidence (default: the score)


@dataclasses.dataclass
class _Cluster:
    members: list  # of _Member
    flips: list  # of bool, per member, relative to the cluster's own side naming
    views: frozenset
    joints: np.ndarray = None
    valid: np.ndarray = None
    count: np.ndarray = None
    robust_mm: float | None = None

    def update(self):
        if self.robust_mm is not None:
            return self._update_robust(float(self.robust_mm))
        acc = np.zeros((NUM_JOINTS, 3))
        cnt = np.zeros(NUM_JOINTS, np.int64)
        for m, f in zip(self.members, self.flips):
            j, v = (m.joints[FLIP_PERM], m.valid[FLIP_PERM]) if f else (m.joints, m.valid)
            acc += np.where(v[:, None], j, 0.0)
            cnt += v
        self.count = cnt
        self.valid = cnt > 0
        self.joints = np.where(self.valid[:, None], acc / np.maximum(cnt, 1)[:, None], 0.0)

    def _update_robust(self, radius: float):
        """Per joint, the members that agree with the largest consensus: each member's joint
        gathers those within ``radius``; the largest group wins (ties: the larger summed
        joint score), and its mean is the joint. Views that disagree by more are outvoted;
        of two that disagree, the one with the higher joint score is kept."""
        pts = [[] for _ in range(NUM_JOINTS)]
        for m, f in zip(self.members, self.flips):
            perm = FLIP_PERM if f else np.arange(NUM_JOINTS)
            js = m.joint_scores if m.joint_scores is not None else np.full(NUM_JOINTS, m.score)
            for j in range(NUM_JOINTS):
                if m.valid[perm[j]]:
                    pts[j].append((m.joints[perm[j]], float(js[perm[j]])))
        self.joints = np.zeros((NUM_JOINTS, 3))
        self.count = np.zeros(NUM_JOINTS, np.int64)
        for j, cand in enumerate(pts):
            if not cand:
                continue
            p = np.stack([c[0] for c in cand])
            s = np.array([c[1] for c in cand])
            near = np.linalg.norm(p[:, None] - p[None], axis=-1) <= radius  # (n, n)
            rank = [(int(near[i].sum()), float(s[near[i]].sum()), -i) for i in range(len(p))]
            best = max(range(len(p)), key=lambda i: rank[i])
            self.joints[j] = p[near[best]].mean(0)
            self.count[j] = int(near[best].sum())
        self.valid = self.count > 0

    @property
    def key(self) -> tuple[int, int]:
        return min(m.key for m in self.members)


def _check_skeleton(s, v: int, i: int):
    where = f"fuse: view {v} skeleton {i}"
    try:
        joints = np.asarray(s.joints, np.float64)
        valid = np.asarray(s.valid)
        score = float(s.score)
    except (AttributeError, TypeError) as e:
        raise ValueError(
            f"{where}: expected a Skeleton3D (joints, valid, score), got {type(s).__name__}"
        ) from e
    if joints.shape != (NUM_JOINTS, 3):
        raise ValueError(f"{where}: joints must be ({NUM_JOINTS}, 3), got {joints.shape}")
    if valid.shape != (NUM_JOINTS,):
        raise ValueError(f"{where}: valid must be ({NUM_JOINTS},), got {valid.shape}")
    if valid.dtype != bool:
        if not np.all(np.isin(valid, (0, 1))):
            raise ValueError(f"{where}: valid must be boolean or 0/1")
        valid = valid.astype(bool)
    if not np.isfinite(score):
        raise ValueError(f"{where}: non-finite score {score}")
    bad = valid & ~np.all(np.isfinite(joints), axis=1)
    if np.any(bad):
        names = [JOINT_NAMES[j] for j in np.flatnonzero(bad)]
        raise ValueError(
            f"{where}: non-finite coordinates on valid joints {names}; mark "
            "missing joints invalid instead"
        )
    if np.any(valid) and np.max(np.abs(joints[valid])) < _METRES_SUSPECT_MM:
        raise ValueError(
            f"{where}: all valid coordinates are within {_METRES_SUSPECT_MM:g} of the origin "
            f"(max |x| = {np.max(np.abs(joints[valid])):.3g}); these look like metres, but "
            "fuse expects room-frame millimetres"
        )
    views = tuple(int(x) for x in getattr(s, "views", ()) or ())
    if views and v not in views:
        raise ValueError(f"{where}: is listed under view {v} but its views are {views}")
    js = getattr(s, "joint_scores", None)
    if js is not None:
        js = np.asarray(js, np.float64)
        if js.shape != (NUM_JOINTS,) or not np.all(np.isfinite(js[valid])):
            raise ValueError(
                f"{where}: joint_scores must be ({NUM_JOINTS},) and finite on valid joints, "
                f"got shape {js.shape}"
            )
    return np.where(valid[:, None], joints, 0.0), valid, score, frozenset(views or (v,)), js


def _side_swap(a: _Cluster, b: _Cluster) -> bool:
    """Whether b's sides must be exchanged to match a's, judged by 3D shoulder positions."""
    keep, swap = [], []
    for sa, sb_keep, sb_swap in ((LSHO, LSHO, RSHO), (RSHO, RSHO, LSHO)):
        if a.valid[sa] and b.valid[sb_keep]:
            keep.append(np.linalg.norm(a.joints[sa] - b.joints[sb_keep]))
        if a.valid[sa] and b.valid[sb_swap]:
            swap.append(np.linalg.norm(a.joints[sa] - b.joints[sb_swap]))
    if not keep or not swap:
        return False
    return float(np.mean(swap)) < float(np.mean(keep))


def _check_robust(robust_mm) -> float | None:
    if robust_mm is None:
        return None
    r = float(robust_mm)
    if not np.isfinite(r) or r < _METRES_SUSPECT_MM:
        raise ValueError(
            f"fuse: robust_mm must be None or a finite distance in mm >= {_METRES_SUSPECT_MM:g}, "
            f"got {robust_mm}"
        )
    return r


def _check_settings(threshold_mm, room_bounds_mm) -> tuple[float, np.ndarray | None]:
    """(T_s in mm, room bounds (2, 3) or None) after checking their values."""
    threshold_mm = float(threshold_mm)
    if not np.isfinite(threshold_mm) or threshold_mm <= 0:
        raise ValueError(f"fuse: threshold_mm must be finite and > 0, got {threshold_mm}")
    if threshold_mm < _METRES_SUSPECT_MM:
        raise ValueError(
            f"fuse: threshold_mm={threshold_mm:g} looks like metres; the "
            "threshold is in millimetres (the paper's T_s is 300 mm)"
        )
    bounds = None
    if room_bounds_mm is not None:
        bounds = np.asarray(room_bounds_mm, np.float64)
        if bounds.shape != (2, 3) or not np.all(bounds[0] < bounds[1]):
            raise ValueError(
                f"fuse: room_bounds_mm must be ((xmin, ymin, zmin), (xmax, ymax, "
                f"zmax)) with min < max, got {room_bounds_mm}"
            )
    return threshold_mm, bounds


def _singletons(skeletons, bounds, stats: FuseStats, robust_mm=None) -> list[_Cluster]:
    """One cluster per usable input skeleton (checked; dropped ones counted in ``stats``)."""
    if isinstance(skeletons, (str, bytes)) or not isinstance(skeletons, Sequence):
        raise ValueError("fuse: skeletons must be a list (per view) of lists of skeletons")
    clusters: list[_Cluster] = []
    for v, view in enumerate(skeletons):
        if isinstance(view, (str, bytes)) or not isinstance(view, Sequence):
            raise ValueError(
                f"fuse: view {v} must be a list of skeletons, got {type(view).__name__}"
            )
        if len(view) == 0:
            stats.num_empty_views += 1
        for i, s in enumerate(view):
            stats.num_input += 1
            joints, valid, score, views, js = _check_skeleton(s, v, i)
            if not np.any(valid):
                stats.num_dropped_no_joints += 1
                continue
            if bounds is not None:
                centre = np.median(joints[valid], axis=0)
                if np.any(centre < bounds[0]) or np.any(centre > bounds[1]):
                    stats.num_dropped_out_of_bounds += 1
                    continue
            if not (valid[HEAD] and valid[NECK]):
                stats.num_without_head_or_neck += 1
            c = _Cluster(
                [_Member((v, i), views, joints, valid, score, js)],
                [False],
                views,
                robust_mm=robust_mm,
            )
            c.update()
            clusters.append(c)
    return clusters


def _closest_pair(clusters: list[_Cluster], threshold_mm: float):
    """Indices (a, b) of the closest mergeable pair of clusters, or None."""
    best = None
    for a in range(len(clusters)):
        ca = clusters[a]
        if not (ca.valid[HEAD] and ca.valid[NECK]):
            continue
        for b in range(a + 1, len(clusters)):
            cb = clusters[b]
            if ca.views & cb.views or not (cb.valid[HEAD] and cb.valid[NECK]):
                continue
            dh = np.linalg.norm(ca.joints[HEAD] - cb.joints[HEAD])
            dn = np.linalg.norm(ca.joints[NECK] - cb.joints[NECK])
            if dh < threshold_mm and dn < threshold_mm:
                rank = (0.5 * (dh + dn), *sorted((ca.key, cb.key)))
                if best is None or rank < best[0]:
                    best = (rank, a, b)
    return None if best is None else best[1:]


def _fused_skeleton(c: _Cluster) -> FusedSkeleton:
    """A finished cluster as a :class:`FusedSkeleton`, its side labels decided by vote."""
    order = sorted(range(len(c.members)), key=lambda k: c.members[k].key)
    members = [c.members[k] for k in order]
    flips = np.array([c.flips[k] for k in order], bool)
    n_flip = int(flips.sum())
    if 2 * n_flip != len(flips):
        rename = 2 * n_flip > len(flips)
    else:
        top = max(range(len(members)), key=lambda k: (members[k].score, -k))
        rename = bool(flips[top])
    joints, valid, count = c.joints, c.valid, c.count
    if rename:
        joints, valid, count = joints[FLIP_PERM], valid[FLIP_PERM], count[FLIP_PERM]
        flips = ~flips
    views = tuple(sorted(c.views))
    return FusedSkeleton(
        joints=joints.copy(),
        valid=valid.copy(),
        score=max(m.score for m in members),
        views=views,
        num_support=len(views),
        members=tuple(m.key for m in members),
        flipped=tuple(bool(f) for f in flips),
        joint_support=count.copy(),
    )


def fuse_with_stats(
    skeletons: Sequence[Sequence],
    *,
    threshold_mm: float = 300.0,
    room_bounds_mm=None,
    robust_mm: float | None = None,
) -> tuple[list[FusedSkeleton], FuseStats]:
    """Fuses per-view room-frame skeletons; docs/prior_fusion.md gives the rules.

    Args:
      skeletons: per view, a list of :class:`mvpose_jax.data.types.Skeleton3D` (anything
        with ``joints`` (J, 3) mm room frame, ``valid`` (J,), ``score`` and optionally
        ``views``). A skeleton's supporting views are its ``views`` when set, else its
        list's index.
      threshold_mm: T_s, mm; heads and necks must both be closer than this to merge.
      room_bounds_mm: optional ((xmin, ymin, zmin), (xmax, ymax, zmax)) in mm; skeletons
        whose median valid joint lies outside are dropped and counted.
      robust_mm: None (the mean of every member's joint, the paper's rule), or a body scale
        in mm: per joint, members farther than this from the largest agreeing group are
        outvoted (with two that disagree, the higher joint score wins; skeletons'
        ``joint_scores`` when given, else their scores).

    Returns:
      (fused skeletons, statistics).
    """
    threshold_mm, bounds = _check_settings(threshold_mm, room_bounds_mm)
    robust_mm = _check_robust(robust_mm)
    stats = FuseStats()
    clusters = _singletons(skeletons, bounds, stats, robust_mm)
    while (pair := _closest_pair(clusters, threshold_mm)) is not None:
        a, b = pair
        ca, cb = clusters[a], clusters[b]
        swap = _side_swap(ca, cb)
        merged = _Cluster(
            ca.members + cb.members,
            ca.flips + [f ^ swap for f in cb.flips],
            ca.views | cb.views,
            robust_mm=robust_mm,
        )
        merged.update()
        clusters = [c for k, c in enumerate(clusters) if k not in (a, b)] + [merged]
        stats.num_merges += 1
    out = [_fused_skeleton(c) for c in clusters]
    out.sort(key=lambda f: (-f.num_support, -f.score, f.members[0]))
    stats.num_output = len(out)
    return out, stats


def fuse(
    skeletons: Sequence[Sequence],
    *,
    threshold_mm: float = 300.0,
    room_bounds_mm=None,
    robust_mm: float | None = None,
) -> list[FusedSkeleton]:
    """Fuses per-view room-frame skeletons (paper Section 3.3.1).

    See :func:`fuse_with_stats` for the arguments and docs/prior_fusion.md for the rules.

    Returns:
      The fused skeletons, most supported first.
    """
    return fuse_with_stats(
        skeletons, threshold_mm=threshold_mm, room_bounds_mm=room_bounds_mm, robust_mm=robust_mm
    )[0]
