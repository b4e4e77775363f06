"""Rendering frames, deriving their ground truth, and writing MVOR-layout datasets."""

from __future__ import annotations

import dataclasses
import functools
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from tqdm import tqdm

from mvpose_jax.data.mvor import MVORWriter, image_id_of, multiview_id
from mvpose_jax.data.synthetic import body as body_lib
from mvpose_jax.data.synthetic import cameras as cameras_lib
from mvpose_jax.data.synthetic import scene as scene_lib
from mvpose_jax.data.synthetic.palette import ROOM_PARTS
from mvpose_jax.data.synthetic.preview import contact_sheet
from mvpose_jax.data.synthetic.render import _cast, cast_inputs, check_rig_for_room
from mvpose_jax.data.synthetic.sensor import _sense, sensor_statics
from mvpose_jax.data.synthetic.shade import _surface, shade_inputs
from mvpose_jax.data.types import MultiViewFrame, Person2D, Person3D
from mvpose_jax.geometry import Rig, in_image_bounds

#: the 3D points after the 10 joints in ``keypoints3D``.
EXTRA_POINTS = ("hip_centre", "head_top")


@dataclasses.dataclass
class RenderedFrame:
    """Sensor images and noise-free maps of one multi-view frame.

    Attributes:
      color: (V, H, W, 3) uint8 RGB.
      depth: (V, H, W) uint16 mm, 0 = no reading.
      depth_clean: (V, H, W) float32 noise-free camera z, mm (0 = nothing hit).
      instance: (V, H, W) int32 (0 scenery, k >= 1 person instance k, -1 nothing).
      part: (V, H, W) int32 part codes (:data:`body.PARTS`, :data:`palette.SCENERY_PARTS`).
    """

    color: np.ndarray
    depth: np.ndarray
    depth_clean: np.ndarray
    instance: np.ndarray
    part: np.ndarray


def render_scene(
    sample: scene_lib.SceneSample, rig: Rig, key: jax.Array, cfg: ml_collections.ConfigDict
) -> RenderedFrame:
    """Ray-casts, shades and applies the sensor model to one scene seen by ``rig``."""
    cast_args, cast_static = cast_inputs(sample.scene, rig, int(cfg.render.tile))
    shade_args = shade_inputs(sample.scene, rig, sample.lighting, ROOM_PARTS)
    # Three compiled stages: fused into one, XLA's layout and fusion choices slow the
    # per-pixel work down (about 2x on CPU).
    depth, ids, face = _cast(*cast_args, **cast_static)
    color, cos_view, luma, irp, inst, part = _shade_stage(
        depth, ids, face, shade_args, exact_normals=bool(cfg.render.exact_normals)
    )
    color_u8, depth_u16 = _sense(
        key, color, depth, cos_view, luma, irp, shade_args[1][:, 0], **sensor_statics(cfg.sensor)
    )
    out = (color_u8, depth_u16, depth, inst, part)
    return RenderedFrame(*(np.asarray(x) for x in jax.device_get(out)))


@functools.partial(jax.jit, static_argnames=("exact_normals",))
def _shade_stage(depth, ids, face, shade_args, *, exact_normals):
    prim = jnp.where(ids > 0, ids - 1, -1)
    color, _, cos_view, luma, irp, inst, part = _surface(
        depth, prim, face, *shade_args, exact_normals=exact_normals
    )
    return color, cos_view, luma, irp, inst, part


def project_points(rig: Rig, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection (no distortion) of room points (N, 3) into every view.

    Returns:
      uv (V, N, 2) pixels (-1e6 behind a camera) and z (V, N) mm.
    """
    cfw = np.asarray(rig.cameras.cam_from_world, np.float64)
    pc = np.einsum("vij,nj->vni", cfw[:, :3, :3], points_world) + cfw[:, None, :3, 3]
    z = pc[..., 2]
    safe = np.where(z > 1e-6, z, 1.0)
    f = np.asarray(rig.cameras.focal, np.float64)[:, None, :]
    c = np.asarray(rig.cameras.principal, np.float64)[:, None, :]
    uv = pc[..., :2] / safe[..., None] * f + c
    return np.where((z > 1e-6)[..., None], uv, -1e6), z


def joint_visibility(
    rig: Rig,
    joints_world: np.ndarray,
    instance_id: int,
    instance: np.ndarray,
    depth_clean: np.ndarray,
    tol_mm: float,
):
    """Per-view 2D joints and visibility flags of one person.

    Args:
      joints_world: (J, 3) room mm.
      instance_id: the person's instance id.
      instance: (V, H, W) instance map; depth_clean: (V, H, W) noise-free depth, mm.
      tol_mm: how far in front of a joint its own body surface may be.

    Returns:
      uv (V, J, 2) float and vis (V, J) int (2 visible, 1 occluded, 0 outside the image).
    """
    uv, z = project_points(rig, joints_world)
    nv, h, w = instance.shape
    inside = (z > 0) & in_image_bounds(uv[..., 0], uv[..., 1], w, h)
    col = np.clip(np.round(uv[..., 0]), 0, w - 1).astype(int)
    row = np.clip(np.round(uv[..., 1]), 0, h - 1).astype(int)
    vidx = np.arange(nv)[:, None]
    hit_inst = instance[vidx, row, col]
    hit_z = depth_clean[vidx, row, col]
    own_near = (hit_inst == instance_id) & (np.abs(hit_z - z) <= tol_mm)
    nothing_in_front = (hit_z <= 0) | (hit_z >= z)
    vis = np.where(inside, np.where(own_near | nothing_in_front, 2, 1), 0)
    return uv, vis.astype(np.int32)


def annotate_frame(
    sample: scene_lib.SceneSample,
    rig: Rig,
    rendered: RenderedFrame,
    image_ids: tuple[int, ...],
    cfg: ml_collections.ConfigDict,
    keep_3d: list[Person3D] | None = None,
):
    """2D and 3D ground truth of a rendered frame, in MVOR's conventions.

    3D (``annotations3D``): the 10 joints of every clinician in the reference (camera 1)
    frame, mm, followed by 2 extra points, the hip centre and the head top
    (:data:`EXTRA_POINTS`; 12 points, as MVOR). 3D visibility is 2 when the joint is visible
    in at least one view, else 1.

    2D (``annotations``), per view and person with at least ``annotation.min_pixels``
    visible pixels (scaled to the image area): the projection of the 3D joints (pinhole, as
    MVOR's tools) with visibility 2 (visible), 1 (occluded: the first surface along the
    joint's ray is more than ``annotation.visibility_tol_mm`` in front of it, or in front of
    it and not that person) or 0 with (0, 0) for a joint outside the image (MVOR annotates
    only inside the image). The box is the bounding box of the person's visible pixels.
    People with fewer than 3 joints inside the image get a box only (``only_bbox``). The
    patient gets a box only, ``person_role`` "patient" and ``person_id`` -1, as in MVOR.

    Args:
      keep_3d: when given (re-rendering an annotated file), these 3D annotations are
        returned unchanged instead of being derived from the scene.

    Returns:
      (persons2d: per view a list of :class:`Person2D`, persons3d: list of :class:`Person3D`).
    """
    nv, h, w = rendered.instance.shape
    min_px = max(1, int(round(cfg.annotation.min_pixels * h * w / (640 * 480))))
    fid = multiview_id(image_ids)
    ref_from_world = np.linalg.inv(np.asarray(rig.world_from_ref, np.float64))
    persons2d: list[list[Person2D]] = [[] for _ in range(nv)]
    persons3d: list[Person3D] = []
    for p in sample.persons:
        mask = rendered.instance == p.instance
        counts = mask.reshape(nv, -1).sum(1)
        uv, vis = joint_visibility(
            rig,
            p.joints,
            p.instance,
            rendered.instance,
            rendered.depth_clean,
            cfg.annotation.visibility_tol_mm,
        )
        for v in range(nv):
            if counts[v] >= min_px:
                persons2d[v].append(_person2d(p, mask[v], uv[v], vis[v], image_ids[v]))
        if p.role != "clinician" or keep_3d is not None:
            continue
        persons3d.append(_person3d(p, vis, ref_from_world, fid))
    if keep_3d is not None:
        persons3d = list(keep_3d)
    return persons2d, persons3d


def _person2d(p: scene_lib.PersonSample, mask, uv, vis, image_id: int) -> Person2D:
    """One view's 2D annotation of a person: the box of its pixels ``mask`` (H, W), its
    joints ``uv`` (J, 2) with visibility ``vis`` (J,) unless it gets a box only."""
    rows = np.nonzero(mask.any(1))[0]
    cols = np.nonzero(mask.any(0))[0]
    bbox = np.array([cols[0], rows[0], cols[-1] - cols[0] + 1, rows[-1] - rows[0] + 1], np.float64)
    kp = np.zeros((10, 3))
    only_bbox = p.role == "patient" or int((vis > 0).sum()) < 3
    if not only_bbox:
        ok = vis > 0
        kp[ok, :2] = uv[ok]
        kp[ok, 2] = vis[ok]
    return Person2D(
        image_id=int(image_id),
        person_id=int(p.person_id),
        role=p.role,
        keypoints=kp,
        bbox=bbox,
        only_bbox=bool(only_bbox),
    )


def _person3d(p: scene_lib.PersonSample, vis, ref_from_world, fid: str) -> Person3D:
    """A clinician's 3D annotation in the reference camera's frame, with the extra points;
    ``vis`` (V, J) its per-view visibility."""
    vis3 = np.where((vis == 2).any(0), 2, 1).astype(np.int32)
    kp3 = p.joints @ ref_from_world[:3, :3].T + ref_from_world[:3, 3]
    extra = body_lib.extra_points(p.joints, p.height)
    extra_ref = extra @ ref_from_world[:3, :3].T + ref_from_world[:3, 3]
    extra_v = np.array([min(vis3[4], vis3[5]), vis3[0]], np.float64)
    return Person3D(
        frame_id=fid,
        person_id=int(p.person_id),
        keypoints=kp3,
        visibility=vis3,
        role="clinician",
        extra_keypoints=np.concatenate([extra_ref, extra_v[:, None]], 1),
    )


def frame_keys(seed: int, index: int):
    """Host generator and JAX key of frame ``index`` (deterministic in (seed, index))."""
    return (
        np.random.default_rng([int(seed), int(index)]),
        jax.random.fold_in(jax.random.key(int(seed)), int(index)),
    )


def synth_frame(
    cfg: ml_collections.ConfigDict,
    rig: Rig,
    index: int,
    day: int,
    day_index: int,
    num_people: int | None = None,
):
    """Samples, renders and annotates frame ``index`` of a dataset.

    Returns:
      (MultiViewFrame with images and annotations, SceneSample, RenderedFrame).
    """
    rng, key = frame_keys(cfg.seed, index)
    sample = scene_lib.sample_scene(
        rng, cfg, num_people=num_people, cameras=np.asarray(rig.cameras.center, np.float64)
    )
    frame, rendered = render_frame(sample, rig, key, cfg, day, day_index)
    return frame, sample, rendered


def render_frame(sample, rig: Rig, key: jax.Array, cfg, day: int, day_index: int):
    """Renders and annotates a sampled scene as frame ``day_index`` of recording ``day``.

    Returns:
      (MultiViewFrame with images and annotations, RenderedFrame).
    """
    check_rig_for_room(rig, sample.scene.room)
    rendered = render_scene(sample, rig, key, cfg)
    image_ids = tuple(image_id_of(day, v + 1, day_index) for v in range(rig.num_views))
    p2d, p3d = annotate_frame(sample, rig, rendered, image_ids, cfg)
    frame = MultiViewFrame(
        frame_id=multiview_id(image_ids),
        image_ids=image_ids,
        day=day,
        rig=rig,
        color=rendered.color,
        depth=rendered.depth,
        persons2d=p2d,
        persons3d=p3d,
    )
    return frame, rendered


def dataset_rig(cfg: ml_collections.ConfigDict) -> Rig:
    """The dataset's rig, deterministic in ``cfg.seed`` (one calibration for all days)."""
    return cameras_lib.sample_rig(np.random.default_rng([int(cfg.seed), 2**31 - 1]), cfg)


def _check_config(cfg):
    if int(cfg.frames) < 1:
        raise ValueError(f"frames must be >= 1, got {cfg.frames}")
    if int(cfg.days) < 1 or int(cfg.days) > 9:
        raise ValueError(f"days must be in 1..9 (MVOR image ids hold one digit), got {cfg.days}")
    if int(cfg.frames) < int(cfg.days):
        raise ValueError(f"frames ({cfg.frames}) must be at least days ({cfg.days})")


def day_schedule(frames: int, days: int) -> list[tuple[int, int]]:
    """(day, index within the day) of each frame: frames split evenly over days 1..D."""
    out, counters = [], {}
    for i in range(frames):
        d = 1 + i * days // frames
        out.append((d, counters.get(d, 0)))
        counters[d] = counters.get(d, 0) + 1
    return out


def generate_dataset(
    out_dir: str | os.PathLike,
    config: ml_collections.ConfigDict,
    *,
    preview: str | os.PathLike | None = None,
    preview_width: int = 320,
    preview_frames: int = 3,
    progress: bool = True,
) -> Path:
    """Writes ``config.frames`` synthetic frames as an MVOR-layout dataset.

    Args:
      out_dir: dataset root (``dayN/camM/{color,depth}/NNNNNN.png`` and
        ``annotations/mvor.json``).
      config: the synthetic config (:func:`config.get_config`).
      preview: optional PNG path of a contact sheet of the first frames.
      preview_width, preview_frames: width of each sheet image (pixels) and rows.
      progress: show a tqdm progress bar.

    Returns:
      The annotation JSON path.
    """
    cfg = config
    _check_config(cfg)
    rig = dataset_rig(cfg)
    out_dir = Path(out_dir)
    info = {
        "description": "synthetic operating room (mvpose_jax.data.synthetic)",
        "version": "1.0",
        "seed": int(cfg.seed),
        "frames": int(cfg.frames),
        "days": int(cfg.days),
        "extra_points3D": list(EXTRA_POINTS),
    }
    writer = MVORWriter(out_dir, info=info)
    sheet = []
    try:
        for i, (day, idx) in enumerate(
            tqdm(
                day_schedule(int(cfg.frames), int(cfg.days)),
                desc="synthetic frames",
                disable=not progress,
            )
        ):
            frame, sample, rendered = synth_frame(cfg, rig, i, day, idx)
            writer.add(frame)
            if preview is not None and len(sheet) < preview_frames:
                sheet.append(frame)
    finally:
        path = writer.close()
    if preview is not None:
        contact_sheet(sheet, preview, tile_width=preview_width)
    return path


__all__ = [
    "RenderedFrame",
    "annotate_frame",
    "dataset_rig",
    "day_schedule",
    "frame_keys",
    "render_frame",
    "generate_dataset",
    "joint_visibility",
    "project_points",
    "render_scene",
    "synth_frame",
    "EXTRA_POINTS",
]
