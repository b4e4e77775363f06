"""Library side of ``experiments/multiview.py`` (Table 2) and ``experiments/sweep_lambdas.py``.

Inputs of the refinement per frame come from a named source (``config.init``,
``config.scores``):

* ``init = "perturbed_gt"``: initial 3D skeletons are the ground truth (room frame) with
  Gaussian noise whose scale depends on a number of supporting views drawn from
  ``config.support_share`` (``config.init_sigma_mm[s - 1]`` for the free joints,
  ``config.head_neck_sigma_mm[s - 1]`` for head and neck); it stands in for the fusion
  output until the detector → pictorial → prior → fuse chain is run on the same frames.
* ``scores = "gt_blobs"``: score maps are Gaussian blobs (peak ``blob_peak``, sigma
  ``blob_sigma_cells``) at the ground-truth projections jittered by ``blob_jitter_cells``,
  each part dropped with probability ``blob_miss``, plus ``clutter_blobs`` false blobs per
  part and view; a stand-in for detector score maps.

Depth is always the dataset's own depth images. The number reported for each run says
which sources produced it (``metrics.json`` → ``sources``).
"""

from __future__ import annotations

import time

import jax.numpy as jnp
import numpy as np

from mvpose_jax import geometry
from mvpose_jax.multiview import refine as R
from mvpose_jax.skeleton import HEAD, NECK, NUM_JOINTS


def gt_room(frame):
    """(P, J, 3) room-frame ground truth and (P, J) validity of a frame's 3D annotations."""
    if not frame.persons3d:
        return np.zeros((0, NUM_JOINTS, 3)), np.zeros((0, NUM_JOINTS), bool)
    ref = np.stack([p.keypoints for p in frame.persons3d]).astype(np.float32)
    valid = np.stack([p.valid for p in frame.persons3d])
    room = np.asarray(geometry.ref_to_world(frame.rig, jnp.asarray(ref)), np.float64)
    return room, valid


def perturbed_init(gt, valid, rng, config):
    """Initial skeletons from the ground truth; returns joints, valid, support (N,)."""
    n = len(gt)
    share = np.asarray(config.support_share, np.float64)
    support = rng.choice(np.arange(1, len(share) + 1), size=n, p=share / share.sum())
    sig = np.asarray(config.init_sigma_mm, np.float64)[support - 1]
    sig_hn = np.asarray(config.head_neck_sigma_mm, np.float64)[support - 1]
    noise = rng.normal(size=gt.shape) * sig[:, None, None]
    noise[:, [HEAD, NECK]] = rng.normal(size=(n, 2, 3)) * sig_hn[:, None, None]
    return gt + noise, valid.copy(), support


def blob_scores(rig, gt, valid, rng, config, stride=8, offset=3.5):
    """(V, J, h, w) float32 synthetic score maps (module docstring)."""
    H, W = rig.image_size
    h, w = H // stride, W // stride
    rr, cc = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    out = np.zeros((rig.num_views, NUM_JOINTS, h, w), np.float32)
    s2 = 2 * config.blob_sigma_cells ** 2

    def blob(cx, cy):
        return np.exp(-((cc - cx) ** 2 + (rr - cy) ** 2) / s2)

    for v in range(rig.num_views):
        cam = rig.camera(v)
        for p in range(len(gt)):
            uv, z = geometry.project(cam, jnp.asarray(gt[p], jnp.float32))
            uv, z = np.asarray(uv), np.asarray(z)
            for j in range(NUM_JOINTS):
                if not valid[p, j] or z[j] <= 0 or rng.random() < config.blob_miss:
                    continue
                cx = (uv[j, 0] - offset) / stride + rng.normal() * config.blob_jitter_cells
                cy = (uv[j, 1] - offset) / stride + rng.normal() * config.blob_jitter_cells
                out[v, j] = np.maximum(out[v, j], config.blob_peak * blob(cx, cy))
        for j in range(NUM_JOINTS):
            for _ in range(config.clutter_blobs):
                out[v, j] = np.maximum(out[v, j], rng.uniform(0.3, 0.8)
                                       * blob(rng.uniform(0, w), rng.uniform(0, h)))
    return out


def frame_inputs(frame, rng, config):
    """Everything the refinement needs for one frame, or None when it has no person."""
    gt, valid = gt_room(frame)
    keep = valid[:, HEAD] & valid[:, NECK]
    gt, valid = gt[keep], valid[keep]
    if len(gt) == 0:
        return None
    if config.init != "perturbed_gt":
        raise ValueError(f"refine_experiment: unknown init source {config.init!r} "
                         f"(this experiment supports 'perturbed_gt')")
    if config.scores != "gt_blobs":
        raise ValueError(f"refine_experiment: unknown score source {config.scores!r} "
                         f"(this experiment supports 'gt_blobs')")
    init, ivalid, support = perturbed_init(gt, valid, rng, config)
    scores = blob_scores(frame.rig, gt, valid, rng, config)
    if frame.depth is None:
        raise ValueError(f"refine_experiment: frame {frame.frame_id} has no depth images "
                         f"(load the dataset with its image root)")
    return dict(gt=gt, valid=valid, init=init, init_valid=ivalid, support=support,
                scores=scores, depth=frame.depth)


def pad(x, n, fill):
    x = np.asarray(x)
    if len(x) > n:
        raise ValueError(f"refine_experiment: {len(x)} people exceed max_people={n}")
    return np.concatenate([x, np.full((n - len(x),) + x.shape[1:], fill, x.dtype)])


def refine_frame(inp, rig, lambdas, mu, config, polish_steps=0):
    """Refines a frame's padded skeletons; returns (N, J, 3) room mm (unpadded)."""
    n = len(inp["init"])
    maps = R.prepare_maps(inp["scores"], inp["depth"], R.EnergyConfig())
    x = pad(inp["init"].astype(np.float32), config.max_people, 0.0)
    v = pad(inp["init_valid"], config.max_people, False)
    res = R.refine_batch(x, v, maps, rig, lambdas, part_lengths=mu,
                         schedule=tuple(tuple(s) for s in config.schedule),
                         polish_steps=polish_steps)
    return np.asarray(res.joints)[:n], res


def to_predictions(frame, joints_room, valid, support):
    from mvpose_jax.evaluate import predictions3d_from_arrays

    ref = np.asarray(geometry.world_to_ref(frame.rig, jnp.asarray(joints_room, jnp.float32)))
    return predictions3d_from_arrays(frame.frame_id, ref, valid, np.ones(len(ref)), support)


def run_table2(dataset, mu, config, progress=print):
    """Initial / after opt. / opt. without Phi_depth (/ + polish) predictions and errors3d."""
    from mvpose_jax.evaluate import errors3d

    rng = np.random.default_rng(config.seed)
    variants = {"initial": None, "after_opt": (config.lambdas, 0),
                "opt_no_depth": ((config.lambdas[0], 0.0), 0)}
    if config.polish_steps > 0:
        variants["after_opt_polish"] = (config.lambdas, config.polish_steps)
    preds = {k: [] for k in variants}
    examples = []
    t0 = time.perf_counter()
    frame_ids = dataset.frame_ids[:config.max_frames] if config.max_frames else dataset.frame_ids
    for i, fid in enumerate(frame_ids):
        frame = dataset.frame(fid)
        inp = frame_inputs(frame, rng, config)
        if inp is None:
            continue
        out = {}
        for name, spec in variants.items():
            if spec is None:
                joints = inp["init"]
            else:
                joints, _ = refine_frame(inp, frame.rig, np.asarray(spec[0], np.float32), mu,
                                         config, polish_steps=spec[1])
            out[name] = joints
            preds[name] += to_predictions(frame, joints, inp["init_valid"], inp["support"])
        if len(examples) < config.num_figures:
            examples.append(dict(frame=frame, inp=inp, out=out))
        if progress and (i + 1) % 10 == 0:
            progress(f"  {i + 1}/{len(frame_ids)} frames, {time.perf_counter() - t0:.0f} s")
    metrics = {k: errors3d(dataset, p) for k, p in preds.items()}
    return metrics, preds, examples, time.perf_counter() - t0


def lambda_grid(config):
    l1 = np.asarray(config.lambda1_values, np.float32)
    l2 = np.asarray(config.lambda2_values, np.float32)
    return l1, l2, np.stack(np.meshgrid(l1, l2, indexing="ij"), -1).reshape(-1, 2)


def run_sweep(dataset, mu, config, progress=print):
    """Mean 3D error (mm, free joints) over a (lambda1, lambda2) grid, vmapped per frame."""
    rng = np.random.default_rng(config.seed)
    l1, l2, grid = lambda_grid(config)
    total = np.zeros(len(grid))
    count = 0
    t0 = time.perf_counter()
    frame_ids = dataset.frame_ids[:config.max_frames]
    for i, fid in enumerate(frame_ids):
        frame = dataset.frame(fid)
        inp = frame_inputs(frame, rng, config)
        if inp is None:
            continue
        n = len(inp["init"])
        maps = R.prepare_maps(inp["scores"], inp["depth"], R.EnergyConfig())
        size = 4 if n <= 4 else config.max_people  # two padded sizes, two compilations
        x = pad(inp["init"].astype(np.float32), size, 0.0)
        v = pad(inp["init_valid"], size, False)
        res = R.refine_grid(x, v, maps, frame.rig, grid, part_lengths=mu,
                            schedule=tuple(tuple(s) for s in config.schedule))
        J = np.asarray(res.joints)[:, :n]  # (G, n, J, 3)
        err = np.linalg.norm(J - inp["gt"][None], axis=-1)  # (G, n, J)
        m = inp["valid"].copy()
        m[:, [HEAD, NECK]] = False
        total += (err * m[None]).sum((1, 2))
        count += int(m.sum())
        if progress and (i + 1) % 10 == 0:
            progress(f"  {i + 1}/{len(frame_ids)} frames, {time.perf_counter() - t0:.0f} s")
    mean = (total / max(count, 1)).reshape(len(l1), len(l2))
    best = np.unravel_index(np.argmin(mean), mean.shape)
    return dict(lambda1=l1.tolist(), lambda2=l2.tolist(), mean_error_mm=mean.tolist(),
                best=dict(lambda1=float(l1[best[0]]), lambda2=float(l2[best[1]]),
                          mean_error_mm=float(mean[best])),
                joints_evaluated=count, frames=len(frame_ids),
                seconds=time.perf_counter() - t0)
