"""NumPy reference of single-view inference, written plainly on the host (the tests' oracle)."""

from __future__ import annotations

import numpy as np

from mvpose_jax.pictorial.config import PSConfig
from mvpose_jax.skeleton import NUM_JOINTS, PARENTS, ROOT, TREE_EDGES

_ORDER_TOP_DOWN = []


def _top_down() -> list[int]:
    if not _ORDER_TOP_DOWN:
        order = [ROOT]
        for node in order:
            order += [c for c in range(NUM_JOINTS) if PARENTS[c] == node]
        _ORDER_TOP_DOWN.extend(order)
    return _ORDER_TOP_DOWN


def _masked_median(vals: np.ndarray) -> float:
    v = vals[vals > 0]
    return float(np.median(v)) if v.size else 0.0


def depth_at(depth: np.ndarray, uv: np.ndarray, config: PSConfig) -> np.ndarray:
    """Depth (mm) at pixels ``uv`` (N, 2): masked median windows (see :mod:`.candidates`)."""
    h, w = depth.shape
    out = np.zeros(len(uv))
    for n, (u, v) in enumerate(np.asarray(uv, np.float64)):
        pu, pv = int(np.round(u)), int(np.round(v))
        for size, step in ((config.median_size, 1), (config.search_size, config.search_step)):
            r = np.arange(-(size // 2), size // 2 + 1, step)
            ys, xs = pv + r, pu + r
            ys = ys[(ys >= 0) & (ys < h)]
            xs = xs[(xs >= 0) & (xs < w)]
            med = (
                _masked_median(depth[np.ix_(ys, xs)].astype(np.float64))
                if ys.size and xs.size
                else 0.0
            )
            if med > 0:
                out[n] = med
                break
    return out


def local_peaks(scores: np.ndarray) -> np.ndarray:
    """Scores (J, h, w) at 3x3 local maxima (ties included, outside cells ignored), -1
    elsewhere."""
    _, h, w = scores.shape
    padded = np.pad(scores, ((0, 0), (1, 1), (1, 1)), constant_values=-np.inf)
    pooled = np.max(
        [
            padded[:, 1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
            for dy in (-1, 0, 1)
            for dx in (-1, 0, 1)
        ],
        axis=0,
    )
    return np.where(scores >= pooled, scores, -1.0)


def candidates(scores: np.ndarray, depth: np.ndarray, focal, principal, config: PSConfig) -> dict:
    """Top-K local maxima per part: dict of uv (J,K,2), score, depth, xyz, valid, depth_valid."""
    scores = np.asarray(scores, np.float64)
    nj, h, w = scores.shape
    k = min(config.num_candidates, h * w)
    peak = local_peaks(scores).reshape(nj, -1)
    out = {n: [] for n in ("uv", "score", "valid")}
    for j in range(nj):
        idx = np.argsort(-peak[j], kind="stable")[:k]
        vals = peak[j, idx]
        r, c = idx // w, idx % w
        dc = np.zeros(k)
        dr = np.zeros(k)
        if config.subcell:
            for n in range(k):
                s0 = scores[j, r[n], c[n]]
                if 0 < c[n] < w - 1:
                    sm, sp = scores[j, r[n], c[n] - 1], scores[j, r[n], c[n] + 1]
                    den = sm - 2 * s0 + sp
                    if den < -1e-8:
                        dc[n] = np.clip(0.5 * (sm - sp) / den, -0.5, 0.5)
                if 0 < r[n] < h - 1:
                    sm, sp = scores[j, r[n] - 1, c[n]], scores[j, r[n] + 1, c[n]]
                    den = sm - 2 * s0 + sp
                    if den < -1e-8:
                        dr[n] = np.clip(0.5 * (sm - sp) / den, -0.5, 0.5)
        cell = np.stack([c + dc, r + dr], -1)
        out["uv"].append((config.stride * cell + config.offset) / config.input_scale)
        out["score"].append(np.maximum(vals, 0.0))
        out["valid"].append(
            (vals >= 0) & ((vals >= config.min_score) | (np.arange(k) < config.min_keep))
        )
    cand = {n: np.stack(v) for n, v in out.items()}
    z = depth_at(np.asarray(depth), cand["uv"].reshape(-1, 2), config).reshape(nj, k)
    xy = (cand["uv"] - np.asarray(principal, np.float64)) / np.asarray(focal, np.float64)
    cand["depth"] = z
    cand["depth_valid"] = z > 0
    cand["xyz"] = np.where(
        (z > 0)[..., None], np.concatenate([xy * z[..., None], z[..., None]], -1), 0.0
    )
    return cand


def virtual_candidates(cand: dict, anchors, config: PSConfig) -> dict:
    """Reference of :func:`.candidates.with_virtual`: ``cand`` followed by, for every part
    with a parent, one candidate per parent candidate i < V at that candidate plus the
    part's mean anchor, scored ``virtual_score``, without depth."""
    nv = int(config.virtual_candidates)
    if nv == 0:
        return cand
    nj = cand["score"].shape[0]
    anchors = np.asarray(anchors, np.float64)
    extra = {
        "uv": np.zeros((nj, nv, 2)),
        "score": np.full((nj, nv), float(np.float32(config.virtual_score))),
        "valid": np.zeros((nj, nv), bool),
        "depth": np.zeros((nj, nv)),
        "depth_valid": np.zeros((nj, nv), bool),
        "xyz": np.zeros((nj, nv, 3)),
    }
    for c in range(nj):
        p = int(PARENTS[c])
        if p < 0:
            continue
        for i in range(nv):
            if cand["valid"][p, i]:
                extra["valid"][c, i] = True
                extra["uv"][c, i] = cand["uv"][p, i] + anchors[c].mean(axis=0)
    return {n: np.concatenate([cand[n], extra[n]], axis=1) for n in cand}


def _bilinear(field: np.ndarray, x: float, y: float) -> np.ndarray:
    """One (2, h, w) field read at cell (x = column, y = row), clamped to the map."""
    _, h, w = field.shape
    x, y = min(max(x, 0.0), w - 1.0), min(max(y, 0.0), h - 1.0)
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    x1, y1 = min(x0 + 1, w - 1), min(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    top = field[:, y0, x0] * (1 - fx) + field[:, y0, x1] * fx
    bottom = field[:, y1, x0] * (1 - fx) + field[:, y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def limb_scores(limb_fields: np.ndarray, cand: dict, config: PSConfig) -> np.ndarray:
    """(J, K, K) [child, k_parent, k_child] line integrals of the limb fields (E, 2, h, w)
    along every candidate segment, one sample at a time (see :mod:`..limbs`)."""
    fields = np.asarray(limb_fields, np.float64)
    uv = np.asarray(cand["uv"], np.float64)
    k = uv.shape[1]
    n = config.limb_samples
    out = np.zeros((NUM_JOINTS, k, k))
    for e, (p, c) in enumerate(TREE_EDGES):
        for kp in range(k):
            for kc in range(k):
                seg = uv[c, kc] - uv[p, kp]
                norm = float(np.hypot(seg[0], seg[1]))
                if norm <= 1e-6:
                    continue
                unit = seg / norm
                total = 0.0
                for i in range(n):
                    pt = uv[p, kp] + (i + 0.5) / n * seg
                    cell = (pt * config.input_scale - config.offset) / config.stride
                    total += float(_bilinear(fields[e], cell[0], cell[1]) @ unit)
                out[c, kp, kc] = total / n
    return out


def potentials(params, cand: dict, config: PSConfig, limb_fields=None):
    """Unaries (J, S), pairwise (J, S, S) [c, s_parent, s_child], mask (J, S); s = k*m + t.

    With ``limb_fields`` (E, 2, h, w), ``params.limb[c]`` times the line integral
    (:func:`limb_scores`) is added to every type pair of edge c."""
    m = int(np.asarray(params.b_node).shape[1])
    nj, k = cand["score"].shape
    s = np.clip(cand["score"], config.score_eps, 1 - config.score_eps)
    phi = np.log(s) - np.log1p(-s)
    mask = np.repeat(cand["valid"], m, axis=1)
    pairwise = np.zeros((nj, k * m, k * m))
    if config.mode == "argmax":
        return np.repeat(phi, m, axis=1), pairwise, mask
    alpha = np.asarray(params.alpha, np.float64)
    b_node = np.asarray(params.b_node, np.float64)
    unaries = (alpha[:, None, None] * phi[:, :, None] + b_node[:, None, :]).reshape(nj, k * m)
    w = np.asarray(params.w, np.float64)
    b_edge = np.asarray(params.b_edge, np.float64)
    anchors = np.asarray(params.anchors, np.float64)
    lengths = np.asarray(params.lengths, np.float64)
    limb = None
    if limb_fields is not None:
        limb = limb_scores(limb_fields, cand, config)
        limb_w = np.asarray(params.limb, np.float64)
    for c in range(nj):
        p = PARENTS[c]
        if p < 0:
            continue
        table = np.zeros((k, m, k, m))
        disp = cand["uv"][c][None, :, :] - cand["uv"][p][:, None, :]  # (Kp, Kc, 2)
        if config.use_3d:
            d = np.linalg.norm(cand["xyz"][c][None] - cand["xyz"][p][:, None], axis=-1) / 1000.0
            d3 = np.abs(d - (lengths[c] if config.length_anchor else 0.0))
            d3 = np.minimum(d3, config.max_d3_m)
            both = cand["depth_valid"][c][None, :] & cand["depth_valid"][p][:, None]
            d3 = np.where(both, d3, config.missing_depth_m)
        else:
            d3 = np.zeros((k, k))
        for tc in range(m):
            rel = (disp - anchors[c, tc]) / config.disp_scale_px
            psi = np.stack([d3, rel[..., 0], rel[..., 0] ** 2, rel[..., 1], rel[..., 1] ** 2], -1)
            for tp in range(m):
                table[:, tp, :, tc] = psi @ w[c, tp, tc] + b_edge[c, tp, tc]
                if limb is not None:
                    table[:, tp, :, tc] += limb_w[c] * limb[c]
        pairwise[c] = table.reshape(k * m, k * m)
    return unaries, pairwise, mask


def _max_product(unaries, pairwise, mask):
    """Root max-marginals (S,) and argmax tables (J, S) by a bottom-up loop over nodes."""
    belief = np.where(mask, unaries, -np.inf)
    argmax = np.zeros(belief.shape, np.int64)
    for c in reversed(_top_down()[1:]):
        tab = pairwise[c] + belief[c][None, :]
        argmax[c] = np.argmax(tab, axis=1)
        belief[PARENTS[c]] = belief[PARENTS[c]] + tab.max(axis=1)
    return belief[ROOT], argmax


def _backtrack(argmax, root_state: int) -> np.ndarray:
    states = np.zeros(NUM_JOINTS, np.int64)
    states[ROOT] = root_state
    for c in _top_down()[1:]:
        states[c] = argmax[c, states[PARENTS[c]]]
    return states


def _decoded(cand, config, unaries, pairwise, mask):
    """(root score, states) of the decoded configurations in decreasing score order."""
    m = unaries.shape[1] // cand["score"].shape[1]
    if config.decoding == "exclusive":
        free = np.asarray(cand["valid"], bool).copy()
        out = []
        for _ in range(config.max_people):
            root_scores, argmax = _max_product(unaries, pairwise, mask & np.repeat(free, m, 1))
            best = int(np.argmax(root_scores))
            val = root_scores[best]
            if not (np.isfinite(val) and val > config.threshold):
                break
            states = _backtrack(argmax, best)
            free[np.arange(NUM_JOINTS), states // m] = False
            out.append((float(val), states))
        return out
    root_scores, argmax = _max_product(unaries, pairwise, mask)
    r = min(config.num_roots, len(root_scores))
    order = np.argsort(-root_scores, kind="stable")[:r]
    return [
        (float(root_scores[s]), _backtrack(argmax, s))
        for s in order
        if np.isfinite(root_scores[s]) and root_scores[s] > config.threshold
    ]


def detect(params, scores, depth, focal, principal, config: PSConfig, limb_fields=None) -> dict:
    """Reference of :func:`.inference.detect`; returns a dict of the Skeletons2D fields."""
    cand = candidates(scores, depth, focal, principal, config)
    cand = virtual_candidates(cand, params.anchors, config)
    unaries, pairwise, mask = potentials(params, cand, config, limb_fields)
    m = unaries.shape[1] // cand["score"].shape[1]
    kept = []
    box = config.part_box_px
    for val, states in _decoded(cand, config, unaries, pairwise, mask):
        kk = states // m
        uv = cand["uv"][np.arange(NUM_JOINTS), kk]
        suppressed = False
        for other in kept:
            d = np.abs(uv - other["uv"])
            inter = np.prod(np.maximum(box - d, 0.0), axis=-1)
            if np.mean(inter / (2 * box * box - inter)) > config.nms_overlap:
                suppressed = True
                break
        if suppressed:
            continue
        j = np.arange(NUM_JOINTS)
        dv = cand["depth_valid"][j, kk]
        kept.append(
            {
                "uv": uv,
                "xyz_cam": np.where(dv[:, None], cand["xyz"][j, kk], 0.0),
                "joint_valid": dv,
                "types": states % m,
                "part_scores": cand["score"][j, kk],
                "score": val,
            }
        )
        if len(kept) == config.max_people:
            break
    p = config.max_people
    out = {
        "uv": np.zeros((p, NUM_JOINTS, 2)),
        "xyz_cam": np.zeros((p, NUM_JOINTS, 3)),
        "joint_valid": np.zeros((p, NUM_JOINTS), bool),
        "types": np.zeros((p, NUM_JOINTS), np.int64),
        "part_scores": np.zeros((p, NUM_JOINTS)),
        "score": np.full(p, -np.inf),
        "valid": np.zeros(p, bool),
    }
    for i, sk in enumerate(kept):
        for name, val in sk.items():
            out[name][i] = val
        out["valid"][i] = True
    return out
