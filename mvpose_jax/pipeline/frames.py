"""Frames as the pipeline consumes them: checks, dropped views, loading from a dataset."""

from __future__ import annotations

import dataclasses
import pathlib
from collections.abc import Sequence

import jax
import numpy as np

from mvpose_jax.data.mvor import load_mvor
from mvpose_jax.data.types import MultiViewFrame
from mvpose_jax.geometry import Rig

__all__ = [
    "MIN_DEPTH_SHARE",
    "FrameInput",
    "check_frame",
    "depth_share",
    "format_view_quality",
    "load_frame",
    "open_dataset",
    "sub_rig",
    "view_quality",
]

#: a view whose share of pixels with a depth reading is below this counts as "low depth"
#: (a Kinect-like sensor indoors reads most of the image; a camera that reads under a
#: quarter of it is occluded, mis-registered or failing).
MIN_DEPTH_SHARE = 0.25


@dataclasses.dataclass
class FrameInput:
    """One frame as the pipeline consumes it, after :func:`check_frame`.

    Attributes:
      frame_id: the multi-view id.
      image_ids: the V' image ids of the views present.
      views: (V',) indices of the present views in the full rig.
      num_views: V, the views of the full rig.
      rig: the rig of the present views (``world_from_ref`` of the full rig).
      color: (V', H, W, 3) uint8.
      depth: (V', H, W) uint16 mm, 0 = no reading.
      missing_views: indices of the dropped views.
      day: the recording day (0 when the frame does not say).
      depth_valid: (V',) share of each present view's pixels with a depth reading.
    """

    frame_id: str
    image_ids: tuple[int, ...]
    views: tuple[int, ...]
    num_views: int
    rig: Rig
    color: np.ndarray
    depth: np.ndarray
    missing_views: tuple[int, ...] = ()
    day: int = 0
    depth_valid: tuple[float, ...] = ()


def sub_rig(rig: Rig, views: Sequence[int]) -> Rig:
    """The rig of a subset of views (same reference frame)."""
    idx = np.asarray(list(views), np.int64)
    if idx.size == 0:
        raise ValueError("sub_rig: no views")
    if idx.min() < 0 or idx.max() >= rig.num_views:
        raise ValueError(f"sub_rig: views {idx.tolist()} outside the rig's {rig.num_views}")
    return Rig(jax.tree.map(lambda x: x[idx], rig.cameras), rig.world_from_ref)


def _per_view(images, nv: int, what: str, frame_id: str) -> list:
    if images is None:
        return [None] * nv
    if isinstance(images, np.ndarray):
        if images.shape[0] != nv:
            raise ValueError(f"frame {frame_id}: {what} has {images.shape[0]} views, the rig {nv}")
        return [images[v] for v in range(nv)]
    images = list(images)
    if len(images) != nv:
        raise ValueError(f"frame {frame_id}: {what} has {len(images)} views, the rig {nv}")
    return images


def check_frame(frame, *, color=None, depth=None) -> FrameInput:
    """Validates a frame and drops missing views.

    Args:
      frame: a :class:`mvpose_jax.data.types.MultiViewFrame` (or any object with
        ``frame_id``, ``image_ids``, ``rig``, ``color``, ``depth``).
      color, depth: override the frame's images: (V, ...) arrays or lists of V arrays with
        None for a missing view.

    Returns:
      A :class:`FrameInput` of the present views.

    Raises:
      ValueError: no view has both images; views of different sizes; an image of the wrong
        shape or dtype; colour and depth sizes that differ from each other or from the rig.
    """
    fid = str(frame.frame_id)
    rig = frame.rig
    nv = rig.num_views
    image_ids = tuple(int(i) for i in frame.image_ids)
    if len(image_ids) != nv:
        raise ValueError(f"frame {fid}: {len(image_ids)} image ids for a rig of {nv} views")
    colors = _per_view(frame.color if color is None else color, nv, "color", fid)
    depths = _per_view(frame.depth if depth is None else depth, nv, "depth", fid)
    present, missing = [], []
    sizes = {}
    for v in range(nv):
        c, d = colors[v], depths[v]
        if c is None or d is None:
            missing.append(v)
            continue
        c, d = np.asarray(c), np.asarray(d)
        if c.ndim != 3 or c.shape[-1] != 3:
            raise ValueError(f"frame {fid} view {v}: color must be (H, W, 3), got {c.shape}")
        if d.ndim != 2:
            raise ValueError(f"frame {fid} view {v}: depth must be (H, W), got {d.shape}")
        if c.shape[:2] != d.shape:
            raise ValueError(
                f"frame {fid} view {v}: color {c.shape[:2]} and depth {d.shape} sizes differ"
            )
        if c.dtype != np.uint8:
            raise ValueError(f"frame {fid} view {v}: color must be uint8, got {c.dtype}")
        if d.dtype != np.uint16:
            raise ValueError(
                f"frame {fid} view {v}: depth must be uint16 millimetres, got {d.dtype}"
            )
        sizes[v] = d.shape
        present.append(v)
    if not present:
        raise ValueError(f"frame {fid}: no view has both a color and a depth image")
    if len(set(sizes.values())) > 1:
        raise ValueError(
            f"frame {fid}: views have different image sizes "
            + ", ".join(f"view {v}: {h}x{w}" for v, (h, w) in sizes.items())
        )
    (h, w) = next(iter(sizes.values()))
    if (h, w) != tuple(rig.image_size):
        raise ValueError(
            f"frame {fid}: images are {h}x{w} but the rig's cameras are "
            f"{rig.image_size[0]}x{rig.image_size[1]}"
        )
    color_arr = np.stack([np.asarray(colors[v]) for v in present])
    depth_arr = np.stack([np.asarray(depths[v]) for v in present])
    return FrameInput(
        frame_id=fid,
        image_ids=tuple(image_ids[v] for v in present),
        views=tuple(present),
        num_views=nv,
        rig=rig if not missing else sub_rig(rig, present),
        color=color_arr,
        depth=depth_arr,
        missing_views=tuple(missing),
        day=int(getattr(frame, "day", 0) or 0),
        depth_valid=tuple(depth_share(d) for d in depth_arr),
    )


def open_dataset(annotations: str, root: str = "", days: Sequence[int] = ()):
    """Opens an MVOR-layout dataset for the pipeline.

    Args:
      annotations: the annotation JSON.
      root: the image root (the folder holding ``dayN/``); "" = the folder above the JSON's
        folder (MVOR's and the synthetic generator's layout, ``ROOT/annotations/x.json``).
      days: keep only these recording days (empty = all).

    Raises:
      FileNotFoundError: the annotation file or the image root does not exist.
      ValueError: the dataset (or the selected days) has no frames.
    """
    if not annotations:
        raise ValueError("no annotation file given (set data.annotations)")
    ann = pathlib.Path(annotations).expanduser()
    if not ann.is_file():
        raise FileNotFoundError(f"annotation file not found: {ann}")
    root_p = pathlib.Path(root).expanduser() if root else ann.resolve().parent.parent
    if not root_p.is_dir():
        raise FileNotFoundError(f"image root not found: {root_p}")
    ds = load_mvor(ann, root=root_p)
    if days:
        ds = ds.split([int(d) for d in days])
    if len(ds) == 0:
        what = f" on days {list(days)}" if days else ""
        raise ValueError(f"{ann}: the recording has no frames{what}")
    return ds


def load_frame(dataset, frame_id: str) -> FrameInput:
    """Loads one frame's images for the pipeline; a view whose PNG is missing is dropped.

    Raises:
      ValueError: no view of the frame has both images, or views differ in size.
    """
    ids = dataset.image_ids_of(frame_id)
    colors, depths = [], []
    for iid in ids:
        try:
            c = dataset.load_color(iid)
            d = dataset.load_depth(iid)
        except FileNotFoundError:
            c = d = None
        colors.append(c)
        depths.append(d)
    frame = MultiViewFrame(
        frame_id=frame_id,
        image_ids=ids,
        day=dataset.day_of(frame_id),
        rig=dataset.rig_for(frame_id),
    )
    return check_frame(frame, color=colors, depth=depths)


def depth_share(depth: np.ndarray) -> float:
    """The share of a depth image's pixels with a reading (non-zero)."""
    depth = np.asarray(depth)
    return float(np.count_nonzero(depth)) / depth.size if depth.size else 0.0


def view_quality(records, *, min_depth_share: float = MIN_DEPTH_SHARE) -> dict:
    """Per camera, what the frames of a run lacked: views dropped (a missing PNG), views
    without any depth reading, and views with a depth share below ``min_depth_share``.

    Args:
      records: result records (``results.jsonl`` lines: ``views``, ``missing_views``,
        ``depth_valid``, ``image_ids``) or frame summaries of the same keys; error lines
        are skipped.

    Returns:
      {"min_depth_share", "cameras": {"cam<k>": {"frames", "dropped", "no_depth",
      "low_depth", "median_depth_share"}}} with cameras numbered from 1 (MVOR's cam_id).
    """
    cams: dict[int, dict] = {}
    for rec in records:
        if "error" in rec:
            continue
        present = list(rec.get("views", []))
        shares = list(rec.get("depth_valid", []))
        for v in list(present) + list(rec.get("missing_views", [])):
            cams.setdefault(int(v), {"frames": 0, "dropped": 0, "shares": []})["frames"] += 1
        for v in rec.get("missing_views", []):
            cams[int(v)]["dropped"] += 1
        for v, share in zip(present, shares):
            cams[int(v)]["shares"].append(float(share))
    out = {}
    for v in sorted(cams):
        c = cams[v]
        sh = np.asarray(c.pop("shares"), np.float64)
        c["no_depth"] = int(np.sum(sh == 0))
        c["low_depth"] = int(np.sum(sh < float(min_depth_share)))
        c["median_depth_share"] = float(np.median(sh)) if sh.size else None
        out[f"cam{v + 1}"] = c
    return {"min_depth_share": float(min_depth_share), "cameras": out}


def format_view_quality(quality: dict) -> str:
    """Lines on the cameras whose views were dropped or lack depth ("" when none did)."""
    bound = quality["min_depth_share"]
    lines = []
    for cam, c in quality["cameras"].items():
        if c["dropped"] or c["low_depth"]:
            share = c["median_depth_share"]
            median = "none" if share is None else f"{share:.2f}"
            lines.append(
                f"  {cam}: {c['dropped']} of {c['frames']} views dropped (image missing), "
                f"{c['no_depth']} without any depth reading, {c['low_depth']} with depth on "
                f"< {100 * bound:.0f} % of the pixels (median share {median})"
            )
    if not lines:
        return ""
    return "\n".join(["Views the frames lack (per camera):"] + lines)
