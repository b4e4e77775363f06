"""Re-rendering an MVOR annotation file: its 3D people, in their poses, seen by its cameras."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import ml_collections
import numpy as np
from tqdm import tqdm

from mvpose_jax.data.mvor import MVORWriter, load_mvor
from mvpose_jax.data.synthetic import body as body_lib
from mvpose_jax.data.synthetic import cameras as cameras_lib
from mvpose_jax.data.synthetic import scene as scene_lib
from mvpose_jax.data.synthetic.generate import annotate_frame, frame_keys, render_scene
from mvpose_jax.data.synthetic.preview import contact_sheet
from mvpose_jax.data.synthetic.primitives import Primitives, Scene
from mvpose_jax.data.synthetic.render import check_rig_for_room
from mvpose_jax.data.types import MultiViewFrame, Person3D
from mvpose_jax.files import write_json_atomic
from mvpose_jax.geometry import Rig
from mvpose_jax.skeleton import JOINT_NAMES, LHIP, RHIP


def _room_points(rig: Rig, p: Person3D) -> np.ndarray:
    T = np.asarray(rig.world_from_ref, np.float64)
    return p.keypoints @ T[:3, :3].T + T[:3, 3]


def estimate_floor(skeletons_room: list[np.ndarray], valid: list[np.ndarray]) -> float:
    """Floor height (mm) of MVOR's room frame from annotated skeletons.

    MVOR's files do not hold the floor: it is taken as the median hip height minus 930 mm
    (the hip height of a standing 1.75 m person), kept at least 500 mm below every
    annotated joint (without hips: 900 mm below the lowest joint, at most).
    """
    hips, lowest = [], []
    for j, v in zip(skeletons_room, valid):
        if v[LHIP] or v[RHIP]:
            hips.append(np.mean(j[[k for k in (LHIP, RHIP) if v[k]], 2]))
        if v.any():
            lowest.append(j[v, 2].min())
    if not lowest:
        raise ValueError("estimate_floor: no annotated joints")
    floor = (np.median(hips) - 930.0) if hips else min(lowest) - 900.0
    return float(min(floor, min(lowest) - 500.0))


def scene_from_skeletons(
    rng: np.random.Generator,
    cfg: ml_collections.ConfigDict,
    rig: Rig,
    people: list[tuple[np.ndarray, np.ndarray, int, str]],
    floor_z: float,
):
    """A scene with given room-frame skeletons.

    Args:
      people: (joints (10, 3) room mm, valid (10,) bool, person_id, role) per person.
      floor_z: floor height, mm.

    Returns:
      (SceneSample, list of filled-joint masks (10,) per person).
    """
    c = cfg.copy_and_resolve_references()
    with c.unlocked():
        c.room.floor_z = float(floor_z)
        c.table.top_z = min(float(c.table.top_z), float(floor_z) + 1100.0)
    centres = np.asarray(rig.cameras.center, np.float64)
    room = scene_lib.room_around(centres, floor_z, float(c.room.height), rng=rng)
    with c.unlocked():
        c.room.height = float(room.hi[2] - room.lo[2])
    bodies, persons, filled_all = [], [], []
    instance = 1
    for joints, valid, pid, role in people:
        j, filled = body_lib.fill_missing_joints(joints, valid)
        ap = scene_lib.sample_appearance(rng, c, patient=role == "patient")
        h = body_lib.estimate_height(j)
        bodies.append(body_lib.build_body(j, ap, instance=instance, floor_z=floor_z, height=h))
        persons.append(
            scene_lib.PersonSample(
                j,
                body_lib.generate_legs(j, floor_z, h),
                h,
                role,
                instance,
                int(pid),
                "annotated",
                filled,
            )
        )
        filled_all.append(filled)
        instance += 1
    with c.unlocked():
        c.patient_prob = 1.0 if cfg.mvor.patient else 0.0
        if not cfg.mvor.equipment:
            for k in ("anaesthesia", "monitors", "instrument_tables", "iv_poles", "lamps"):
                c.equipment[k] = (0, 0)
            c.equipment.c_arm_prob = 0.0
    base = scene_lib.sample_scene(rng, c, num_people=0, room=room, avoid=bodies)
    # Renumber the base scene's patient after the annotated people.
    base_prims = base.scene.primitives
    inst = base_prims.instance.copy()
    for p in base.persons:
        inst[base_prims.instance == p.instance] = instance
        persons.append(dataclasses.replace(p, instance=instance))
        filled_all.append(np.zeros(10, bool))
        instance += 1
    base_prims = dataclasses.replace(base_prims, instance=inst)
    prims_list = [base_prims] + bodies
    lighting = base.lighting
    prims = Primitives.concatenate(prims_list)
    return scene_lib.SceneSample(Scene(prims, room), persons, lighting), filled_all


def render_mvor(
    annotations: str | os.PathLike,
    out_dir: str | os.PathLike,
    config: ml_collections.ConfigDict,
    *,
    frames: int | None = None,
    preview: str | os.PathLike | None = None,
    preview_width: int = 320,
    preview_frames: int = 3,
    progress: bool = True,
) -> Path:
    """Renders the annotated frames of an MVOR annotation file.

    For every multi-view frame with 3D annotations, a synthetic room is built around the
    file's rig (table at the room origin as in MVOR, a patient and equipment as in
    :func:`scene.sample_scene`), the annotated skeletons become bodies
    (:func:`body.build_body`, legs generated down to the floor) and the frame is rendered
    with the sensor model. The output keeps the input's image ids, file names and 3D ground
    truth (unchanged, missing joints still visibility 0) and holds the rendered 2D ground
    truth. Missing joints are filled by :func:`body.fill_missing_joints` so that a whole
    body can be drawn, and flagged, never passed off as annotations: every 3D and 2D entry
    of such a person carries ``filled_joints`` (their names), their 3D visibility stays 0
    and their 2D keypoints are left unannotated (0, 0, 0). The floor is
    ``config.mvor.floor_z``, or :func:`estimate_floor` when that is NaN.

    Args:
      annotations: the input annotation JSON.
      out_dir: output dataset root.
      config: the synthetic config; ``config.image`` sets the render size (the file's
        cameras are rescaled when it differs from theirs), ``config.seed`` the appearance.
      frames: render at most this many annotated frames (all when None).
      preview: optional contact-sheet PNG of the first frames.
      preview_width, preview_frames: width of each sheet image (pixels) and rows.

    Returns:
      The output annotation JSON path.

    Raises:
      ValueError: when the file cannot be read or parsed, has no 3D annotations, or a camera
        lies below the floor.
    """
    try:
        ds = load_mvor(annotations)
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"render-mvor: cannot read annotation file {annotations}: {err}") from None
    fids = [f for f in ds.frame_ids if ds.persons3d(f)]
    if not fids:
        raise ValueError(f"render-mvor: {annotations} has no frames with 3D annotations")
    if frames is not None:
        if frames < 1:
            raise ValueError(f"render-mvor: frames must be >= 1, got {frames}")
        fids = fids[:frames]
    cfg = config
    info = {
        "description": f"mvpose_jax.data.synthetic render-mvor of {Path(annotations).name}",
        "version": "1.0",
        "seed": int(cfg.seed),
    }
    writer = MVORWriter(out_dir, info=info, dataset_info=ds.json.get("dataset_info"))
    filled_records: dict[tuple[str, int], list[str]] = {}
    sheet = []
    try:
        for i, fid in enumerate(tqdm(fids, desc="render-mvor", disable=not progress)):
            frame, filled = _render_frame(ds, fid, i, cfg)
            filled_records.update(filled)
            writer.add(frame)
            if preview is not None and len(sheet) < preview_frames:
                sheet.append(frame)
    finally:
        path = writer.close()
    _add_filled_fields(path, filled_records)
    if preview is not None:
        contact_sheet(sheet, preview, tile_width=preview_width)
    return path


def _render_frame(ds, fid: str, index: int, cfg: ml_collections.ConfigDict):
    """Frame ``fid`` of ``ds`` rendered (frame ``index`` of the output, for its random keys):
    (the MultiViewFrame, {(frame id, person id): names of the filled joints})."""
    rig = ds.rig_for(fid)
    h, w = rig.image_size
    if (w, h) != (int(cfg.image.width), int(cfg.image.height)):
        rig = cameras_lib.scale_rig(rig, int(cfg.image.width), int(cfg.image.height))
    p3d = ds.persons3d(fid)
    skels = [_room_points(rig, p) for p in p3d]
    valid = [p.visibility > 0 for p in p3d]
    floor = cfg.mvor.floor_z
    if not np.isfinite(floor):
        floor = estimate_floor(skels, valid)
    centres = np.asarray(rig.cameras.center, np.float64)
    for v, c in enumerate(centres):
        if c[2] <= floor + 300.0:
            raise ValueError(
                f"render-mvor: frame {fid}: camera {v + 1} "
                f"(z = {c[2]:.0f} mm) is not above the floor "
                f"(z = {floor:.0f} mm)"
            )
    rng, key = frame_keys(cfg.seed, index)
    people = [(s, v, p.person_id, p.role) for s, v, p in zip(skels, valid, p3d)]
    sample, filled = scene_from_skeletons(rng, cfg, rig, people, floor)
    check_rig_for_room(rig, sample.scene.room)
    rendered = render_scene(sample, rig, key, cfg)
    ids = ds.image_ids_of(fid)
    p2d, _ = annotate_frame(sample, rig, rendered, ids, cfg, keep_3d=p3d)
    annotated = {p.person_id: f for p, f in zip(sample.persons, filled) if p.person_id >= 0}
    for view in p2d:
        for p in view:
            f = annotated.get(p.person_id)
            if f is not None and f.any():
                p.keypoints[f] = 0.0
    records = {}
    for p, f in zip(p3d, filled[: len(p3d)]):
        if f.any():
            records[(fid, p.person_id)] = [JOINT_NAMES[k] for k in np.nonzero(f)[0]]
    frame = MultiViewFrame(
        frame_id=fid,
        image_ids=ids,
        day=ds.day_of(fid),
        rig=rig,
        color=rendered.color,
        depth=rendered.depth,
        persons2d=p2d,
        persons3d=list(p3d),
        images=[ds.images[k] for k in ids],
    )
    if (w, h) != (int(cfg.image.width), int(cfg.image.height)):
        frame.images = []
    return frame, records


def _add_filled_fields(path: Path, filled: dict[tuple[str, int], list[str]]) -> None:
    """Adds ``filled_joints`` (possibly empty) to every 3D entry and its person's 2D entries."""
    with open(path) as f:
        data = json.load(f)
    image_to_frame = {
        int(i["id"]): mv["id"] for mv in data["multiview_images"] for i in mv["images"]
    }
    for e in data["annotations3D"]:
        e["filled_joints"] = filled.get((e["image_ids"], int(e["person_id"])), [])
    for e in data["annotations"]:
        key = (image_to_frame.get(int(e["image_id"])), int(e["person_id"]))
        if key in filled:
            e["filled_joints"] = filled[key]
    write_json_atomic(path, data)


__all__ = ["estimate_floor", "render_mvor", "scene_from_skeletons"]
