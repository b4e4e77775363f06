"""3D joints re-annotated on the depth surface, the way MVOR's annotations were made."""

from __future__ import annotations

import copy

import jax.numpy as jnp
import numpy as np

from mvpose_jax import geometry, ops
from mvpose_jax.data.mvor import MVORDataset
from mvpose_jax.skeleton import NUM_JOINTS


def surface_joints(
    joints,
    valid,
    depth,
    rig: geometry.Rig,
    *,
    median_size: int = 7,
    in_front_mm: float = 150.0,
    behind_mm: float = 50.0,
):
    """Joints moved onto the depth surface of the views that see them (docs/data.md).

    Args:
      joints: (P, J, 3) room-frame joint centres, mm.
      valid: (P, J) bool.
      depth: (V, H, W) depth images, mm, 0 = no reading (one per camera of ``rig``).
      rig: the cameras.
      median_size: side of the masked median filter applied to each depth image (odd).
      in_front_mm, behind_mm: the accepted range of readings around the centre's depth.

    Returns:
      ((P, J, 3) room-frame joints, (P, J) int number of views whose surface reading was
      used; 0 where the centre was kept or the joint is not valid).

    Raises:
      ValueError: on shapes that do not fit together or a negative range.
    """
    joints = np.asarray(joints, np.float64)
    valid = np.asarray(valid, bool)
    depth = np.asarray(depth)
    if joints.ndim != 3 or joints.shape[-1] != 3 or valid.shape != joints.shape[:2]:
        raise ValueError(
            f"surface_joints: joints must be (P, J, 3) with valid (P, J), got "
            f"{joints.shape} and {valid.shape}"
        )
    if depth.ndim != 3 or depth.shape[0] != rig.num_views:
        raise ValueError(
            f"surface_joints: depth must be (V={rig.num_views}, H, W), got {depth.shape}"
        )
    if depth.shape[1:] != tuple(rig.image_size):
        raise ValueError(
            f"surface_joints: depth images are {depth.shape[1:]} but the rig's "
            f"images are {tuple(rig.image_size)}"
        )
    if in_front_mm < 0 or behind_mm < 0:
        raise ValueError(
            f"surface_joints: in_front_mm and behind_mm must be >= 0, got "
            f"{in_front_mm}, {behind_mm}"
        )
    if joints.size == 0:
        return joints.copy(), np.zeros(valid.shape, np.int64)
    filtered = np.asarray(ops.masked_median_filter(jnp.asarray(depth), median_size), np.float64)
    h, w = depth.shape[1:]
    pts = jnp.asarray(joints.reshape(-1, 3), jnp.float32)
    total = np.zeros((pts.shape[0], 3))
    count = np.zeros(pts.shape[0], np.int64)
    for v in range(rig.num_views):
        cam = rig.camera(v)
        uv, z = (np.asarray(a, np.float64) for a in geometry.project(cam, pts))
        col, row = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
        inside = (z > 0) & geometry.in_image_bounds(col, row, w, h)
        d = np.where(inside, filtered[v, np.clip(row, 0, h - 1), np.clip(col, 0, w - 1)], 0.0)
        ok = inside & (d > 0) & (d >= z - in_front_mm) & (d <= z + behind_mm)
        on_surface = np.asarray(
            geometry.camera_to_world(
                cam,
                geometry.backproject(
                    cam, jnp.asarray(uv, jnp.float32), jnp.asarray(d, jnp.float32)
                ),
            ),
            np.float64,
        )
        total += np.where(ok[:, None], on_surface, 0.0)
        count += ok
    count = count.reshape(valid.shape) * valid
    moved = np.where(
        count[..., None] > 0, total.reshape(joints.shape) / np.maximum(count, 1)[..., None], joints
    )
    return moved, count


def surface_annotations(
    dataset: MVORDataset,
    *,
    median_size: int = 7,
    in_front_mm: float = 150.0,
    behind_mm: float = 50.0,
    progress=None,
) -> MVORDataset:
    """A copy of ``dataset`` whose 3D annotations lie on the depth surface (module doc).

    Args:
      dataset: an MVOR-layout dataset with its image root (the depth images are read).
      median_size, in_front_mm, behind_mm: see :func:`surface_joints`.
      progress: optional print function (one line per 50 frames).

    Returns:
      a new :class:`MVORDataset` over the same images; ``json`` is a modified deep copy
      (the input dataset is not changed). Its ``source`` names the original file.

    Raises:
      ValueError: if the dataset has no image root.
      FileNotFoundError: naming a depth image that is missing.
    """
    if dataset.root is None:
        raise ValueError(
            f"surface_annotations: {dataset.source} was loaded without an image "
            f"root; the depth images are needed"
        )
    data = copy.deepcopy(dataset.json)
    by_frame: dict[str, list[dict]] = {}
    for entry in data["annotations3D"]:
        by_frame.setdefault(str(entry["image_ids"]), []).append(entry)
    for i, (fid, entries) in enumerate(by_frame.items()):
        rig = dataset.rig_for(fid)
        depth = np.stack([dataset.load_depth(iid) for iid in dataset.image_ids_of(fid)])
        pts = [np.asarray(e["keypoints3D"], np.float64).reshape(-1, 4) for e in entries]
        ref = np.stack([p[:NUM_JOINTS, :3] for p in pts])
        valid = np.stack(
            [(p[:NUM_JOINTS, 3] > 0) & ~np.all(p[:NUM_JOINTS, :3] == 0, axis=1) for p in pts]
        )
        room = np.asarray(geometry.ref_to_world(rig, jnp.asarray(ref, jnp.float32)), np.float64)
        moved, count = surface_joints(
            room,
            valid,
            depth,
            rig,
            median_size=median_size,
            in_front_mm=in_front_mm,
            behind_mm=behind_mm,
        )
        new_ref = np.asarray(
            geometry.world_to_ref(rig, jnp.asarray(moved, jnp.float32)), np.float64
        )
        for e, p, r, c in zip(entries, pts, new_ref, count):
            p = p.copy()
            p[:NUM_JOINTS, :3] = np.where((c > 0)[:, None], r, p[:NUM_JOINTS, :3])
            e["keypoints3D"] = [float(x) for x in p.reshape(-1)]
        if progress and (i + 1) % 50 == 0:
            progress(f"  surface annotations: {i + 1}/{len(by_frame)} frames")
    return MVORDataset(data, root=dataset.root, source=f"{dataset.source} (surface joints)")
