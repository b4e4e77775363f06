"""A rendered corpus over many camera rigs and rooms, split by rig into train/fit/val/test.

Each rig is drawn once (:func:`sample_ceiling_rig`) with a room of its own (size, wall and
floor colours, lighting, equipment density: :func:`rig_config`); its frames vary the
people, their poses and clothing, and the equipment layout. Splits never share a rig or a
room:

* ``train``: the detector's training views, as view shards (:mod:`mvpose_jax.data.shards`),
  one shard per rig, at ``corpus.shard_scale``;
* ``fit``, ``val``, ``test``: MVOR-layout datasets (``<split>/dayN/camM/{color,depth}/`` and
  ``<split>/annotations/mvor.json``), one recording day per rig (at most 9), full-size images
  with 2D and 3D ground truth and calibration — ``fit`` for the later stages' learning
  (3DPS, prior, λ), ``val`` for choosing operating points and calibration, ``test`` for
  every reported number.

``corpus.json`` (the manifest) lists the shards and datasets; rendering is resumable (a
rig whose shard is complete, or a split whose annotation file holds all its frames, is
kept).
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import jax
import ml_collections
import numpy as np
from tqdm import tqdm

from mvpose_jax.data import shards as shards_lib
from mvpose_jax.data.mvor import MVORWriter, load_mvor
from mvpose_jax.data.synthetic import scene as scene_lib
from mvpose_jax.data.synthetic.generate import EXTRA_POINTS, render_frame
from mvpose_jax.geometry import Rig, look_at, make_camera, make_rig

SPLITS = ("train", "fit", "val", "test")
_SPLIT_CODE = {s: i + 1 for i, s in enumerate(SPLITS)}
#: MVOR image ids hold the day in one digit.
MAX_DATASET_RIGS = 9


def _rotate_about_axis(R: np.ndarray, angle: float) -> np.ndarray:
    """Rolls a camera (rows of R = camera axes in the world) about its optical axis."""
    c, s = np.cos(angle), np.sin(angle)
    roll = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return roll @ R


def sample_ceiling_rig(
    rng: np.random.Generator, cam_cfg: ml_collections.ConfigDict, num_views: int, image_size
) -> Rig:
    """Draws a ceiling rig: ``num_views`` cameras above and around the table, looking at it.

    Args:
      rng: the rig's generator.
      cam_cfg: ``corpus.camera`` of the config: ``height`` (mm above the floor),
        ``distance`` (horizontal mm from the aimed point), ``min_separation_deg`` between
        azimuths, ``target_xy_std`` / ``target_z`` (aimed point in the room frame),
        ``roll_std_deg``, ``focal`` (px at 640 wide), ``principal_std`` (px), ``floor_z``.
      num_views: cameras.
      image_size: (width, height) pixels.

    Camera 1 is the reference camera of the 3D ground truth, as in MVOR.
    """
    width, height = int(image_size[0]), int(image_size[1])
    if width <= 0 or height <= 0 or num_views < 1:
        raise ValueError(f"sample_ceiling_rig: bad size {width}x{height} or {num_views} views")
    c = cam_cfg
    sep = np.deg2rad(float(c.min_separation_deg))
    azimuths: list[float] = []
    for _ in range(1000):
        a = rng.uniform(0, 2 * np.pi)
        gaps = [abs((a - b + np.pi) % (2 * np.pi) - np.pi) for b in azimuths]
        if all(g >= sep for g in gaps):
            azimuths.append(a)
            if len(azimuths) == num_views:
                break
    if len(azimuths) < num_views:
        raise ValueError(
            f"sample_ceiling_rig: {num_views} cameras cannot be {c.min_separation_deg} deg apart"
        )
    scale = width / 640.0
    cams = []
    for a in azimuths:
        target = np.array(
            [
                rng.normal(0, c.target_xy_std[0]),
                rng.normal(0, c.target_xy_std[1]),
                rng.uniform(*c.target_z),
            ]
        )
        dist = rng.uniform(*c.distance)
        eye = target + np.array([dist * np.cos(a), dist * np.sin(a), 0.0])
        eye[2] = float(c.floor_z) + rng.uniform(*c.height)
        T = look_at(eye, target)
        T[:3, :3] = _rotate_about_axis(T[:3, :3], np.deg2rad(rng.normal(0, c.roll_std_deg)))
        T[:3, 3] = -T[:3, :3] @ eye
        f = rng.uniform(*c.focal) * scale
        pp = np.array([(width - 1) / 2, (height - 1) / 2]) + rng.normal(0, c.principal_std, 2)
        cams.append(
            make_camera([f, f * (1 + rng.normal(0, 5e-4))], pp * 1.0, T, width=width, height=height)
        )
    return make_rig(cams)


def rig_config(base: ml_collections.ConfigDict, rng: np.random.Generator, rig: Rig):
    """The synthetic config of one rig's room: fixed size and height, lighting, equipment.

    Returns:
      (config, room): a copy of ``base`` with the rig's draws, and the room shell every
      frame of the rig shares (it encloses the cameras).
    """
    cfg = copy.deepcopy(base)
    st = base.corpus.room
    centres = np.asarray(rig.cameras.center, np.float64)
    with cfg.unlocked():
        top = centres[:, 2].max() - float(base.room.floor_z) + 250.0
        cfg.room.height = float(max(rng.uniform(*st.height), top))
        sx, sy = rng.uniform(*st.size_x), rng.uniform(*st.size_y)
        cfg.room.size_x, cfg.room.size_y = (sx, sx), (sy, sy)
        amb = rng.uniform(*st.ambient)
        cfg.lighting.ambient = (amb, amb + 0.03)
        inten = rng.uniform(*st.intensity)
        cfg.lighting.intensity = (inten, inten + 0.05)
        cfg.lighting.num_ceiling = int(rng.integers(st.num_lights[0], st.num_lights[1] + 1))
        dense = rng.uniform()
        eq = cfg.equipment
        eq.monitors = (0, 1 + int(2 * dense))
        eq.instrument_tables = (int(dense > 0.3), 1 + int(3 * dense))
        eq.iv_poles = (0, 1 + int(2 * dense))
        eq.lamps = (0, 1 + int(2 * dense))
        eq.c_arm_prob = 0.6 * dense
    room = scene_lib.make_room(rng, cfg, centres)
    return cfg, room


def _rig_rng(seed: int, split: str, rig: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), _SPLIT_CODE[split], int(rig), 2**31 - 1])


def draw_rig(config: ml_collections.ConfigDict, split: str, rig: int):
    """(rig, per-rig config, room) of rig ``rig`` of ``split`` (deterministic in the seed)."""
    co = config.corpus
    rng = _rig_rng(config.seed, split, rig)
    lo, hi = co.views[split] if split == "train" else (co.views.eval, co.views.eval)
    nv = int(rng.integers(int(lo), int(hi) + 1))
    cam = copy.deepcopy(co.camera)
    with cam.unlocked():
        cam.floor_z = float(config.room.floor_z)
    r = sample_ceiling_rig(rng, cam, nv, (config.image.width, config.image.height))
    cfg, room = rig_config(config, rng, r)
    return r, cfg, room


def render_rig_frame(cfg, rig: Rig, room, split: str, rig_index: int, frame: int, day: int):
    """Samples, renders and annotates one frame of a rig (deterministic in its indices)."""
    rng = np.random.default_rng([int(cfg.seed), _SPLIT_CODE[split], int(rig_index), int(frame)])
    key = jax.random.fold_in(
        jax.random.fold_in(jax.random.key(int(cfg.seed)), _SPLIT_CODE[split] * 10_000 + rig_index),
        frame,
    )
    cams = np.asarray(rig.cameras.center, np.float64)
    for attempt in range(5):
        try:
            sample = scene_lib.sample_scene(rng, cfg, room=room, cameras=cams)
            break
        except ValueError:
            if attempt == 4:
                raise
    return render_frame(sample, rig, key, cfg, day, frame)[0]


def _check(config) -> None:
    co = config.corpus
    for s in SPLITS:
        if int(co.rigs[s]) < 0 or int(co.frames[s]) < 1:
            raise ValueError(f"corpus: split {s!r} needs rigs >= 0 and frames >= 1")
    for s in ("fit", "val", "test"):
        if int(co.rigs[s]) > MAX_DATASET_RIGS:
            raise ValueError(
                f"corpus.rigs.{s} = {co.rigs[s]}: an MVOR-layout split holds at most "
                f"{MAX_DATASET_RIGS} rigs (one recording day each)"
            )
    if int(co.rigs.train) < 1:
        raise ValueError("corpus.rigs.train must be >= 1")
    if int(co.rigs.val) < 1 or int(co.rigs.test) < 1:
        raise ValueError("corpus: needs at least one val and one test rig (held-out rigs)")


def _shard_entry(out: Path, split: str, rig: int):
    path = out / split / f"rig_{rig:04d}.npz"
    if path.is_file():
        try:
            sh = shards_lib.read_shard(path)
            return {
                "file": str(path.relative_to(out)),
                "split": split,
                "rig": rig,
                "views": len(sh),
                "bytes": path.stat().st_size,
            }
        except ValueError:
            path.unlink()
    return None


def render_train_rig(config, out: Path, rig_index: int) -> dict:
    """Renders one training rig into a shard (kept when already complete); its manifest entry."""
    entry = _shard_entry(out, "train", rig_index)
    if entry is not None:
        return entry
    rig, cfg, room = draw_rig(config, "train", rig_index)
    frames = [
        render_rig_frame(cfg, rig, room, "train", rig_index, f, 1)
        for f in range(int(config.corpus.frames.train))
    ]
    co = config.corpus
    arrays = shards_lib.views_of_frames(
        frames, float(co.shard_scale), int(co.max_persons), rig=rig_index
    )
    path = out / "train" / f"rig_{rig_index:04d}.npz"
    size = shards_lib.write_shard(
        path, arrays, scale=float(co.shard_scale), split="train", rig=rig_index
    )
    return {
        "file": str(path.relative_to(out)),
        "split": "train",
        "rig": rig_index,
        "views": len(arrays["image_ids"]),
        "bytes": size,
    }


def render_dataset_split(config, out: Path, split: str, progress: bool = True) -> dict:
    """Renders an MVOR-layout split (one day per rig); kept when its annotations are complete."""
    co = config.corpus
    n_rigs, n_frames = int(co.rigs[split]), int(co.frames[split])
    ann = out / split / "annotations" / "mvor.json"
    entry = {
        "split": split,
        "annotations": str(ann.relative_to(out)),
        "root": split,
        "rigs": n_rigs,
        "frames": n_rigs * n_frames,
    }
    if ann.is_file():
        try:
            if len(load_mvor(ann)) == n_rigs * n_frames:
                return entry
        except ValueError:
            pass
    info = {
        "description": f"synthetic operating room corpus, split {split!r} "
        "(mvpose_jax.data.synthetic.corpus)",
        "version": "1.0",
        "seed": int(config.seed),
        "split": split,
        "extra_points3D": list(EXTRA_POINTS),
    }
    with MVORWriter(out / split, info=info) as writer:
        bar = tqdm(total=n_rigs * n_frames, desc=f"corpus {split}", disable=not progress)
        for r in range(n_rigs):
            rig, cfg, room = draw_rig(config, split, r)
            for f in range(n_frames):
                writer.add(render_rig_frame(cfg, rig, room, split, r, f, day=r + 1))
                bar.update(1)
        bar.close()
    return entry


def render_corpus(out_dir, config: ml_collections.ConfigDict, *, progress: bool = True) -> Path:
    """Renders (or completes) the whole corpus; returns the manifest path.

    Args:
      out_dir: corpus root.
      config: a synthetic config with a ``corpus`` block (``configs/corpus.py``).
    """
    _check(config)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    manifest_path = out / "corpus.json"
    co = config.corpus
    datasets = []

    def write(shard_entries):
        shards_lib.write_manifest(
            manifest_path,
            {
                "seed": int(config.seed),
                "shard_scale": float(co.shard_scale),
                "splits": {
                    s: {"rigs": int(co.rigs[s]), "frames_per_rig": int(co.frames[s])}
                    for s in SPLITS
                },
                "shards": shard_entries,
                "datasets": datasets,
                "config": json.loads(config.to_json_best_effort()),
            },
        )

    # Held-out splits first: they are small and everything downstream needs them.
    for split in ("val", "test", "fit"):
        if int(co.rigs[split]) > 0:
            datasets.append(render_dataset_split(config, out, split, progress))
            write([])
    entries = []
    for r in tqdm(range(int(co.rigs.train)), desc="corpus train rigs", disable=not progress):
        entries.append(render_train_rig(config, out, r))
        write(entries)
    return manifest_path


__all__ = [
    "MAX_DATASET_RIGS",
    "SPLITS",
    "draw_rig",
    "render_corpus",
    "render_dataset_split",
    "render_rig_frame",
    "render_train_rig",
    "rig_config",
    "sample_ceiling_rig",
]
