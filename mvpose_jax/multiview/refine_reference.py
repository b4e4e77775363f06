"""A plain NumPy reference of the multi-view refinement (same energy, same exact algorithm)."""

from __future__ import annotations

import numpy as np

from mvpose_jax.skeleton import HEAD, LSHO, NECK, NUM_JOINTS, PARENTS, RSHO, TREE_EDGES

_EDGE_OF_CHILD = {c: e for e, (_, c) in enumerate(TREE_EDGES)}


def _rig_arrays(rig):
    cams = rig.cameras
    return dict(
        T=np.asarray(cams.cam_from_world, np.float64),
        f=np.asarray(cams.focal, np.float64),
        c=np.asarray(cams.principal, np.float64),
        H=int(rig.image_size[0]),
        W=int(rig.image_size[1]),
    )


def _bilinear_np(img, x, y):
    """Corners (M, 2, 2) and weights (M, 2, 2) with coordinates clamped to the grid."""
    h, w = img.shape
    x = np.clip(x, 0.0, w - 1.0)
    y = np.clip(y, 0.0, h - 1.0)
    c0 = np.clip(np.floor(x), 0, w - 2).astype(np.int64)
    r0 = np.clip(np.floor(y), 0, h - 2).astype(np.int64)
    fx, fy = x - c0, y - r0
    vals = np.stack(
        [
            np.stack([img[r0, c0], img[r0, c0 + 1]], -1),
            np.stack([img[r0 + 1, c0], img[r0 + 1, c0 + 1]], -1),
        ],
        -2,
    )
    wts = np.stack([1 - fy, fy], -1)[:, :, None] * np.stack([1 - fx, fx], -1)[:, None, :]
    return vals, wts


def _unary_np(points, joint, conf, depth, rig_arr, cfg):
    """(conf_cost (M,), depth_cost (M,)) of joint ``joint`` at room points (M, 3) mm."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    cc = np.zeros(len(points))
    dc = np.zeros(len(points))
    for v in range(conf.shape[0]):
        T = rig_arr["T"][v]
        pc = points @ T[:3, :3].T + T[:3, 3]
        z = pc[:, 2]
        safe = np.where(z > 1e-6, z, 1.0)
        uv = pc[:, :2] / safe[:, None] * rig_arr["f"][v] + rig_arr["c"][v]
        uv = np.where((z > 1e-6)[:, None], uv, -1e6)
        inside = (
            (uv[:, 0] >= 0)
            & (uv[:, 0] <= rig_arr["W"] - 1)
            & (uv[:, 1] >= 0)
            & (uv[:, 1] <= rig_arr["H"] - 1)
            & (z > cfg.near_mm)
        )
        vals, wts = _bilinear_np(
            conf[v, joint],
            (uv[:, 0] - cfg.offset) / cfg.stride,
            (uv[:, 1] - cfg.offset) / cfg.stride,
        )
        cv = (vals * wts).sum((1, 2))
        vals, wts = _bilinear_np(depth[v], uv[:, 0], uv[:, 1])
        ok = vals > 0
        wsum = (wts * ok).sum((1, 2))
        has = (wsum > 1e-6) & inside
        d = (wts * vals * ok).sum((1, 2)) / np.where(wsum > 1e-6, wsum, 1.0) + cfg.joint_depth_mm
        if cfg.depth_mode == "symmetric":
            seen = inside
            resid = np.minimum(np.abs(d - z) * 1e-3, cfg.tau_m)
            missing = cfg.tau_m
        else:
            behind = (z - d) * 1e-3
            seen = inside & ~(has & (behind > cfg.occlusion_m)) if cfg.occlusion_m else inside
            resid = np.where(
                behind < 0, np.minimum(-behind, cfg.free_cap_m), np.minimum(behind, cfg.tau_m)
            )
            missing = cfg.depth_missing_m
        cc += 1.0 - np.where(seen, cv, 0.0)
        dc += np.where(has, resid, missing)
    return cc, dc


def energy_np(joints, conf, depth, rig, lambdas, mu, cfg) -> float:
    """Eq. (2) for one skeleton (J, 3) room mm, in float64."""
    ra = _rig_arrays(rig)
    X = np.asarray(joints, np.float64)
    conf = np.asarray(conf, np.float64)
    depth = np.asarray(depth, np.float64)
    e = 0.0
    for j in range(NUM_JOINTS):
        cc, dc = _unary_np(X[j][None], j, conf, depth, ra, cfg)
        e += lambdas[0] * cc[0] + lambdas[1] * dc[0]
    for m, (p, c) in enumerate(TREE_EDGES):
        e += abs(np.linalg.norm(X[p] - X[c]) - mu[m]) * 1e-3
    return float(e)


def initialise_np(joints, valid):
    """Missing-joint initialisation of the refinement, (J, 3), (J,) → (J, 3), initialised (J,)."""
    valid = np.asarray(valid, bool) & np.all(np.isfinite(joints), -1)
    X = np.where(valid[:, None], np.nan_to_num(np.asarray(joints, np.float64)), 0.0)
    if not valid[NECK]:
        sh = [j for j in (LSHO, RSHO) if valid[j]]
        if sh:
            X[NECK] = X[sh].mean(0)
        elif valid[HEAD]:
            X[NECK] = X[HEAD]
        elif valid.any():
            X[NECK] = X[valid].mean(0)
    for p, c in TREE_EDGES:
        if not valid[c]:
            X[c] = X[p]
    return X, ~valid


def cube(k, step):
    g = np.stack(np.meshgrid(np.arange(k), np.arange(k), np.arange(k), indexing="ij"), -1)
    return (g.reshape(-1, 3) - (k - 1) / 2.0) * step


def _stage_np(X, conf, depth, rig, lambdas, mu, k, step, cfg, fixed=(HEAD, NECK), extra=None):
    """One exact stage by min-sum over the tree; returns (new X (J, 3), min energy).

    ``extra``: optional (J, H, 3) further labels per joint after its cube (room mm; rows
    with NaN are padding, never chosen; ignored for fixed joints), the association stage's
    union label set.
    """
    ra = _rig_arrays(rig)
    disp = cube(k, step)
    states = []
    unary = []
    for j in range(NUM_JOINTS):
        s = X[j][None] if j in fixed else X[j][None] + disp
        ok = np.ones(len(s), bool)
        if extra is not None and j not in fixed:
            e = np.asarray(extra[j], np.float64).reshape(-1, 3)
            good = np.all(np.isfinite(e), -1)
            s = np.concatenate([s, np.where(good[:, None], e, 0.0)])
            ok = np.concatenate([ok, good])
        cc, dc = _unary_np(s, j, conf, depth, ra, cfg)
        states.append(s)
        unary.append(np.where(ok, lambdas[0] * cc + lambdas[1] * dc, np.inf))
    # Children lists and an order with children before parents.
    children = {j: [] for j in range(NUM_JOINTS)}
    for p, c in TREE_EDGES:
        children[p].append(c)
    order = []

    def visit(j):
        for c in children[j]:
            visit(c)
        order.append(j)

    root = int(np.where(PARENTS < 0)[0][0])
    visit(root)
    total = [u.copy() for u in unary]
    best_child = {}
    for j in order:
        if j == root:
            continue
        p = PARENTS[j]
        dist = np.linalg.norm(states[p][:, None, :] - states[j][None, :, :], axis=-1)
        pair = np.abs(dist - mu[_EDGE_OF_CHILD[j]]) * 1e-3  # (Lp, Lc)
        cand = pair + total[j][None, :]
        best_child[j] = np.argmin(cand, axis=1)
        total[p] = total[p] + cand.min(axis=1)
    lab = {root: int(np.argmin(total[root]))}
    emin = float(total[root][lab[root]])
    for j in reversed(order):
        if j != root:
            lab[j] = int(best_child[j][lab[PARENTS[j]]])
    Xn = np.stack([states[j][lab[j]] for j in range(NUM_JOINTS)])
    return Xn, emin


def refine_np(
    joints,
    valid,
    conf,
    depth,
    rig,
    lambdas,
    mu,
    schedule,
    cfg,
    fixed=(HEAD, NECK),
    hypotheses=None,
):
    """The whole schedule for one skeleton; returns (joints (J, 3), stage energies list).

    Skeletons with no valid joint or none projecting into any view are returned unchanged,
    as in the JAX version. ``hypotheses`` (J, H, 3), NaN = padding: the first stage's label
    set of every free joint is its cube plus these points (the association stage).
    """
    conf = np.asarray(conf, np.float64)
    depth = np.asarray(depth, np.float64)
    X, _ = initialise_np(joints, valid)
    ok = np.asarray(valid, bool) & np.all(np.isfinite(joints), -1)
    ra = _rig_arrays(rig)
    seen = False
    for v in range(conf.shape[0]):
        T = ra["T"][v]
        pc = X[ok] @ T[:3, :3].T + T[:3, 3]
        z = pc[:, 2]
        uv = pc[:, :2] / np.where(z > 1e-6, z, 1.0)[:, None] * ra["f"][v] + ra["c"][v]
        inside = (
            (uv[:, 0] >= 0)
            & (uv[:, 0] <= ra["W"] - 1)
            & (uv[:, 1] >= 0)
            & (uv[:, 1] <= ra["H"] - 1)
            & (z > cfg.near_mm)
        )
        seen |= bool(inside.any())
    e0 = energy_np(X, conf, depth, rig, lambdas, mu, cfg)
    if not seen:
        return X, [e0] * len(schedule)
    energies = []
    for n, (k, step) in enumerate(schedule):
        extra = hypotheses if n == 0 else None
        X, e = _stage_np(X, conf, depth, rig, lambdas, mu, k, step, cfg, fixed, extra)
        energies.append(e)
    return X, energies
