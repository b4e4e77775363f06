"""The score of Eq. (1): appearance, deformation with 3D part lengths, mixture biases."""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
from absl import logging

from mvpose_jax.pictorial.candidates import Candidates
from mvpose_jax.pictorial.config import PSConfig
from mvpose_jax.skeleton import NUM_JOINTS, PARENTS, ROOT

NUM_FEATURES = 5
#: names of the learned arrays of :class:`PSParams` (the rest are training statistics).
_WEIGHT_FIELDS = ("alpha", "w", "b_node", "b_edge")
_SAFE_PARENTS = np.where(PARENTS < 0, ROOT, PARENTS).astype(np.int32)
_EDGE_MASK = (PARENTS >= 0).astype(np.float32)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PSParams:
    """Parameters of the model (rows indexed by the child joint of each edge).

    Attributes:
      alpha: (J,) appearance weights.
      w: (J, m, m, 5) deformation weights w_c^{t_parent, t_child}; the root's row is unused.
      b_node: (J, m) type biases b_i^{t}.
      b_edge: (J, m, m) co-occurrence biases b_c^{t_parent, t_child}; root row unused.
      anchors: (J, m, 2) mean image offset (pixels) child - parent of each child type;
        the root's row is unused (zeros).
      root_centres: (m, 2 * n_root_children) k-means centres of the root's types: its
        children's offsets (pixels) relative to the root, concatenated.
      lengths: (J,) median 3D part length (metres) to the parent; root entry 0.
      limb: (J,) weight of the appearance pairwise term of each edge (the limb-field line
        integral between the parent's and the child's candidates,
        :func:`mvpose_jax.pictorial.limbs.limb_scores`); root entry unused. 0 (the term
        off) unless learned with limb fields; the term enters only when inference is given
        limb fields.
      config: the :class:`PSConfig` the parameters belong to (static).
      trained: False until the parameters were fitted or loaded (static); inference refuses
        untrained parameters except in "argmax" mode.
    """

    alpha: jax.Array
    w: jax.Array
    b_node: jax.Array
    b_edge: jax.Array
    anchors: jax.Array
    root_centres: jax.Array
    lengths: jax.Array
    limb: jax.Array
    config: PSConfig = dataclasses.field(metadata=dict(static=True), default=PSConfig())
    trained: bool = dataclasses.field(metadata=dict(static=True), default=False)

    @property
    def limb_on(self) -> bool:
        """Whether any edge has a non-zero limb weight (host-side)."""
        return bool(np.any(np.asarray(self.limb) != 0))

    @property
    def num_types(self) -> int:
        return int(self.b_node.shape[1])

    def weights(self) -> dict:
        return {k: getattr(self, k) for k in _WEIGHT_FIELDS}

    def with_weights(self, weights: dict, *, trained: bool | None = None) -> PSParams:
        kw = dict(weights)
        if trained is not None:
            kw["trained"] = trained
        return dataclasses.replace(self, **kw)


ROOT_CHILDREN = tuple(int(c) for c in np.flatnonzero(PARENTS == ROOT))


def init_params(
    config: PSConfig, anchors=None, root_centres=None, lengths=None, *, trained: bool = False
) -> PSParams:
    """Parameters with a neutral start: alpha = 1, quadratic displacement and 3D penalties.

    Args:
      config: the model structure.
      anchors: (J, m, 2) type anchors (pixels); zeros when None.
      root_centres: (m, 2 * n_root_children); zeros when None.
      lengths: (J,) metres; zeros when None.
      trained: mark the parameters as usable for inference.
    """
    m = config.num_types
    j = NUM_JOINTS
    w = np.zeros((j, m, m, NUM_FEATURES), np.float32)
    w[..., 0] = -4.0 if config.use_3d else 0.0
    w[..., 2] = -1.0
    w[..., 4] = -1.0
    w *= _EDGE_MASK[:, None, None, None]
    anchors = (
        np.zeros((j, m, 2), np.float32) if anchors is None else np.asarray(anchors, np.float32)
    )
    if root_centres is None:
        root_centres = np.zeros((m, 2 * len(ROOT_CHILDREN)), np.float32)
    lengths = np.zeros(j, np.float32) if lengths is None else np.asarray(lengths, np.float32)
    if anchors.shape != (j, m, 2):
        raise ValueError(f"init_params: anchors must be {(j, m, 2)}, got {anchors.shape}")
    if lengths.shape != (j,):
        raise ValueError(f"init_params: lengths must be ({j},), got {lengths.shape}")
    root_centres = np.asarray(root_centres, np.float32)
    if root_centres.shape != (m, 2 * len(ROOT_CHILDREN)):
        raise ValueError(
            f"init_params: root_centres must be {(m, 2 * len(ROOT_CHILDREN))}, "
            f"got {root_centres.shape}"
        )
    f = lambda x: jnp.asarray(x, jnp.float32)
    return PSParams(
        alpha=f(np.ones(j)),
        w=f(w),
        b_node=f(np.zeros((j, m))),
        b_edge=f(np.zeros((j, m, m))),
        anchors=f(anchors),
        root_centres=f(root_centres),
        lengths=f(lengths),
        limb=f(np.zeros(j)),
        config=config,
        trained=trained,
    )


def argmax_params(config: PSConfig | None = None) -> PSParams:
    """Parameters of the "argmax" baseline (nothing is learned; usable as is)."""
    config = dataclasses.replace(
        config or PSConfig(), mode="argmax", threshold=float("-inf"), max_people=1, num_roots=1
    )
    return init_params(config, trained=True)


def appearance(score: jax.Array, config: PSConfig) -> jax.Array:
    """Log-odds of clipped detector scores."""
    s = jnp.clip(score, config.score_eps, 1.0 - config.score_eps)
    return jnp.log(s) - jnp.log1p(-s)


def _edge_features(params: PSParams, cand: Candidates, config: PSConfig) -> jax.Array:
    """psi for every edge and state pair: (J, K_parent, K_child, m_child, 5).

    The root's row is meaningless (the caller zeroes its scores).
    """
    par = jnp.asarray(_SAFE_PARENTS)
    uv_c = cand.uv[:, None, :, :]  # (J, 1, K, 2)
    uv_p = cand.uv[par][:, :, None, :]  # (J, K, 1, 2)
    disp = uv_c - uv_p  # (J, Kp, Kc, 2)
    rel = (disp[:, :, :, None, :] - params.anchors[:, None, None, :, :]) / config.disp_scale_px
    dc, dr = rel[..., 0], rel[..., 1]  # (J, Kp, Kc, m)
    if config.use_3d:
        d = jnp.linalg.norm(cand.xyz[:, None] - cand.xyz[par][:, :, None] + 1e-9, axis=-1) / 1000.0
        length = params.lengths[:, None, None] if config.length_anchor else 0.0
        d3 = jnp.minimum(jnp.abs(d - length), config.max_d3_m)
        both = cand.depth_valid[:, None, :] & cand.depth_valid[par][:, :, None]
        d3 = jnp.where(both, d3, config.missing_depth_m)
    else:
        d3 = jnp.zeros(disp.shape[:3], jnp.float32)
    d3 = jnp.broadcast_to(d3[..., None], dc.shape)
    return jnp.stack([d3, dc, dc * dc, dr, dr * dr], axis=-1)


def potentials(params: PSParams, cand: Candidates, config: PSConfig, limb=None):
    """Unary and pairwise scores of the tree model over the K x m states.

    Args:
      limb: optional (J, K, K) limb-field line integrals
        (:func:`mvpose_jax.pictorial.limbs.limb_scores`); ``params.limb`` times them is
        added to every type pair of an edge. None: the term is off.

    Returns:
      unaries (J, S), pairwise (J, S, S) as pairwise[c, s_parent, s_child] (root row 0),
      state_mask (J, S) bool; S = K * m with s = k * m + t.
    """
    nj, k = cand.score.shape
    m = params.num_types
    phi = appearance(cand.score, config)
    mask = jnp.repeat(cand.valid, m, axis=1)
    if config.mode == "argmax":
        unaries = jnp.repeat(phi, m, axis=1)
        return unaries, jnp.zeros((nj, k * m, k * m), jnp.float32), mask
    unaries = (params.alpha[:, None, None] * phi[:, :, None] + params.b_node[:, None, :]).reshape(
        nj, k * m
    )
    psi = _edge_features(params, cand, config)  # (J, Kp, Kc, mc, 5)
    e = jnp.einsum("jpcuf,jtuf->jptcu", psi, params.w)  # (J, Kp, mp, Kc, mc)
    e = e + params.b_edge[:, None, :, None, :]
    if limb is not None:
        e = e + params.limb[:, None, None, None, None] * limb[:, :, None, :, None]
    e = e * jnp.asarray(_EDGE_MASK)[:, None, None, None, None]
    return unaries, e.reshape(nj, k * m, k * m), mask


def configuration_score(params: PSParams, cand: Candidates, cand_idx, types, config: PSConfig):
    """Eq. (1) recomputed term by term for one configuration (a direct oracle).

    Args:
      cand_idx: (J,) int candidate index of every joint.
      types: (J,) int mixture type of every joint.

    Returns:
      (total score, per-joint terms (J,)): joint i's term is its unary plus the edge to its
      parent (the root's term has no edge).
    """
    cand_idx = np.asarray(cand_idx)
    types = np.asarray(types)
    uv = np.asarray(cand.uv)[np.arange(NUM_JOINTS), cand_idx]
    xyz = np.asarray(cand.xyz)[np.arange(NUM_JOINTS), cand_idx]
    dv = np.asarray(cand.depth_valid)[np.arange(NUM_JOINTS), cand_idx]
    s = np.asarray(cand.score)[np.arange(NUM_JOINTS), cand_idx]
    eps = config.score_eps
    sc = np.clip(s.astype(np.float64), eps, 1 - eps)
    phi = np.log(sc) - np.log1p(-sc)
    terms = np.zeros(NUM_JOINTS)
    for i in range(NUM_JOINTS):
        if config.mode == "argmax":
            terms[i] = phi[i]
            continue
        terms[i] = float(params.alpha[i]) * phi[i] + float(params.b_node[i, types[i]])
        p = int(PARENTS[i])
        if p < 0:
            continue
        if config.use_3d:
            if dv[i] and dv[p]:
                d = np.linalg.norm(xyz[i] - xyz[p]) / 1000.0
                d3 = abs(d - (float(params.lengths[i]) if config.length_anchor else 0.0))
                d3 = min(d3, config.max_d3_m)
            else:
                d3 = config.missing_depth_m
        else:
            d3 = 0.0
        dc, dr = (uv[i] - uv[p] - np.asarray(params.anchors[i, types[i]])) / config.disp_scale_px
        psi = np.array([d3, dc, dc * dc, dr, dr * dr])
        terms[i] += float(np.asarray(params.w[i, types[p], types[i]]) @ psi)
        terms[i] += float(params.b_edge[i, types[p], types[i]])
    return float(terms.sum()), terms


def save_params(params: PSParams, path: str | os.PathLike, *, metadata: dict | None = None) -> None:
    """Writes ``path/params.npz`` (arrays) and ``path/params.json`` (config, metadata)."""
    os.makedirs(path, exist_ok=True)
    arrays = {
        f.name: np.asarray(getattr(params, f.name))
        for f in dataclasses.fields(params)
        if f.name not in ("config", "trained")
    }
    np.savez(os.path.join(path, "params.npz"), **arrays)
    info = {
        "config": params.config.to_dict(),
        "trained": bool(params.trained),
        "metadata": metadata or {},
    }
    with open(os.path.join(path, "params.json"), "w") as fh:
        json.dump(info, fh, indent=2, default=float)


def load_params(path: str | os.PathLike) -> tuple[PSParams, dict]:
    """Reads parameters written by :func:`save_params`; returns (params, metadata).

    Files written before the limb term existed load with ``limb`` = 0 (the term off;
    logged), and so give exactly their former results.
    """
    npz = os.path.join(path, "params.npz")
    js = os.path.join(path, "params.json")
    if not (os.path.exists(npz) and os.path.exists(js)):
        raise ValueError(f"load_params: {path} has no params.npz / params.json")
    with open(js) as fh:
        info = json.load(fh)
    cfg = info["config"]
    if cfg.get("threshold") is not None:
        cfg["threshold"] = float(cfg["threshold"])
    config = PSConfig.from_mapping(cfg)
    with np.load(npz) as data:
        arrays = {k: jnp.asarray(data[k], jnp.float32) for k in data.files}
    expected = {f.name for f in dataclasses.fields(PSParams)} - {"config", "trained"}
    if "limb" not in arrays and set(arrays) == expected - {"limb"}:
        # Written before the limb term existed: the term is off.
        logging.info("load_params: %s has no limb weights; the limb term is off", path)
        arrays["limb"] = jnp.zeros((NUM_JOINTS,), jnp.float32)
    if set(arrays) != expected:
        raise ValueError(
            f"load_params: {npz} has arrays {sorted(arrays)}, expected {sorted(expected)}"
        )
    params = PSParams(**arrays, config=config, trained=bool(info["trained"]))
    if params.b_node.shape != (NUM_JOINTS, config.num_types):
        raise ValueError(
            f"load_params: b_node shape {params.b_node.shape} does not match "
            f"num_types={config.num_types}"
        )
    return params, info.get("metadata", {})
