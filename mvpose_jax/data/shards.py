"""View shards: single-view RGB-D samples and their 2D keypoints in compact, checked files.

A shard is one ``.npz`` file (zlib-compressed members) holding N views of one camera rig
resized by a common factor ``scale``:

* ``color``: (N, H, W, 3) uint8 RGB (area-resized from the camera image);
* ``depth``: (N, H, W) uint16 mm, 0 = no reading (nearest-neighbour resized, so a missing
  reading never blends with valid ones);
* ``keypoints``: (N, P, J, 3) float32 (u, v, vis) in the resized pixels, vis 0 = absent
  (padded persons and joints outside the image), 1 occluded, 2 visible;
* ``image_ids``: (N,) int64 MVOR image ids; ``rigs``: (N,) int32 the rig of each view;
* ``meta``: a JSON string with ``format``, ``version``, ``scale``, ``split`` and ``rig``.

A corpus manifest (:func:`write_manifest`) lists the shards of each split with their byte
sizes, so a truncated or replaced file is refused by name before it is decoded.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
import zipfile
from pathlib import Path

import cv2
import numpy as np

from mvpose_jax.skeleton import NUM_JOINTS

SHARD_FORMAT = "mvpose_jax.view_shard"
SHARD_VERSION = 1
MANIFEST_FORMAT = "mvpose_jax.corpus"
MANIFEST_VERSION = 1
_MEMBERS = ("color", "depth", "keypoints", "image_ids", "rigs", "meta")


@dataclasses.dataclass
class ViewShard:
    """The arrays of one or more shards (see the module docstring for shapes)."""

    color: np.ndarray
    depth: np.ndarray
    keypoints: np.ndarray
    image_ids: np.ndarray
    rigs: np.ndarray
    scale: float

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])


def keypoints_of(persons, max_persons: int, scale: float) -> np.ndarray:
    """(P, J, 3) float32 keypoints of a view's persons, coordinates multiplied by ``scale``.

    Persons annotated by a box only (``only_bbox``) are skipped; beyond ``max_persons`` the
    rest are dropped; joints with vis <= 0 become (0, 0, 0).
    """
    out = np.zeros((max_persons, NUM_JOINTS, 3), np.float32)
    k = 0
    for p in persons:
        if p.only_bbox or k >= max_persons:
            continue
        kp = np.asarray(p.keypoints, np.float32).copy()
        kp[:, :2] *= scale
        kp[kp[:, 2] <= 0] = 0.0
        out[k] = kp
        k += 1
    return out


def resize_view(color, depth, scale: float):
    """(color, depth) of one view resized by ``scale`` (area for colour, nearest for depth)."""
    ref = color if color is not None else depth
    h, w = max(1, round(ref.shape[0] * scale)), max(1, round(ref.shape[1] * scale))
    c = d = None
    if color is not None:
        interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
        c = cv2.resize(np.ascontiguousarray(color), (w, h), interpolation=interp)
    if depth is not None:
        d = cv2.resize(np.ascontiguousarray(depth), (w, h), interpolation=cv2.INTER_NEAREST)
    return c, d


def views_of_frames(frames, scale: float, max_persons: int, rig: int = 0) -> dict:
    """Shard arrays of every view of ``frames`` (MultiViewFrames with images)."""
    colors, depths, kps, ids = [], [], [], []
    for frame in frames:
        if frame.color is None or frame.depth is None:
            raise ValueError(f"views_of_frames: frame {frame.frame_id} has no colour or depth")
        for v in range(frame.num_views):
            c, d = resize_view(frame.color[v], frame.depth[v], scale)
            colors.append(c)
            depths.append(d)
            persons = frame.persons2d[v] if v < len(frame.persons2d) else []
            kps.append(keypoints_of(persons, max_persons, scale))
            ids.append(frame.image_ids[v])
    if not ids:
        raise ValueError("views_of_frames: no views")
    return {
        "color": np.stack(colors),
        "depth": np.stack(depths),
        "keypoints": np.stack(kps),
        "image_ids": np.asarray(ids, np.int64),
        "rigs": np.full(len(ids), rig, np.int32),
    }


def write_shard(path: str | os.PathLike, arrays: dict, *, scale: float, split: str, rig: int):
    """Writes one shard atomically (temporary file, then ``os.replace``); returns its size."""
    path = Path(path)
    n = len(arrays["image_ids"])
    _check_arrays(arrays, str(path))
    meta = {
        "format": SHARD_FORMAT,
        "version": SHARD_VERSION,
        "scale": float(scale),
        "split": split,
        "rig": int(rig),
        "views": n,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, meta=np.asarray(json.dumps(meta)), **arrays)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path.stat().st_size


def _check_arrays(a: dict, where: str) -> None:
    missing = [k for k in _MEMBERS if k != "meta" and k not in a]
    if missing:
        raise ValueError(f"{where}: shard arrays lack {missing}")
    n = len(a["image_ids"])
    want = {
        "color": (4, np.uint8),
        "depth": (3, np.uint16),
        "keypoints": (4, np.float32),
        "image_ids": (1, np.int64),
        "rigs": (1, np.int32),
    }
    for k, (nd, dt) in want.items():
        x = a[k]
        if x.ndim != nd or x.shape[0] != n or x.dtype != dt:
            raise ValueError(
                f"{where}: {k} must be {nd}-D {np.dtype(dt).name} with {n} views, "
                f"got {x.shape} {x.dtype}"
            )
    if a["color"].shape[1:3] != a["depth"].shape[1:3] or a["color"].shape[3] != 3:
        raise ValueError(f"{where}: color {a['color'].shape} and depth {a['depth'].shape} differ")
    if a["keypoints"].shape[2:] != (NUM_JOINTS, 3):
        raise ValueError(
            f"{where}: keypoints must be (N, P, {NUM_JOINTS}, 3), got {a['keypoints'].shape}"
        )


def read_shard(path: str | os.PathLike, *, expected_bytes: int | None = None) -> ViewShard:
    """Reads and checks one shard.

    Raises:
      ValueError: naming the file when it is missing, truncated (size differs from
        ``expected_bytes`` or the archive is damaged), of another format or version, or holds
        arrays of the wrong shapes or types.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"shard {path}: no such file")
    size = path.stat().st_size
    if expected_bytes is not None and size != int(expected_bytes):
        raise ValueError(
            f"shard {path}: {size} bytes on disk, the manifest lists {expected_bytes} "
            "(truncated or replaced; re-render it)"
        )
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
            names = set(z.files)
            if "meta" not in names:
                raise ValueError(f"shard {path}: no 'meta' member (not a {SHARD_FORMAT} file)")
            meta = json.loads(str(z["meta"]))
            if meta.get("format") != SHARD_FORMAT:
                raise ValueError(
                    f"shard {path}: format {meta.get('format')!r}, expected {SHARD_FORMAT!r}"
                )
            if meta.get("version") != SHARD_VERSION:
                raise ValueError(
                    f"shard {path}: format version {meta.get('version')!r}; this code reads "
                    f"version {SHARD_VERSION} (re-render the corpus)"
                )
            arrays = {k: z[k] for k in _MEMBERS if k != "meta" and k in names}
    except (zipfile.BadZipFile, EOFError, OSError, json.JSONDecodeError) as e:
        raise ValueError(f"shard {path}: damaged or truncated ({type(e).__name__}: {e})") from e
    _check_arrays(arrays, f"shard {path}")
    return ViewShard(scale=float(meta["scale"]), **arrays)


def concatenate(shards: list[ViewShard]) -> ViewShard:
    """One :class:`ViewShard` of several of the same scale, image size and person count."""
    if not shards:
        raise ValueError("concatenate: no shards")
    scales = {s.scale for s in shards}
    shapes = {(s.color.shape[1:], s.keypoints.shape[1:]) for s in shards}
    if len(scales) > 1 or len(shapes) > 1:
        raise ValueError(
            f"concatenate: shards differ in scale {sorted(scales)} or shapes {sorted(shapes)}"
        )
    cat = lambda k: np.concatenate([getattr(s, k) for s in shards])
    return ViewShard(
        color=cat("color"),
        depth=cat("depth"),
        keypoints=cat("keypoints"),
        image_ids=cat("image_ids"),
        rigs=cat("rigs"),
        scale=shards[0].scale,
    )


# ----------------------------------------------------------------------------- manifest


def write_manifest(path: str | os.PathLike, manifest: dict) -> None:
    """Writes a corpus manifest atomically (adds ``format`` and ``version``)."""
    path = Path(path)
    data = dict(manifest, format=MANIFEST_FORMAT, version=MANIFEST_VERSION)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=1)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def read_manifest(path: str | os.PathLike) -> dict:
    """Reads and checks a corpus manifest (``corpus.json``).

    Raises:
      ValueError: on a missing or unreadable file, another format or version, or a manifest
        without ``splits`` / ``shards``.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "corpus.json"
    if not path.is_file():
        raise ValueError(f"corpus manifest {path}: no such file")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"corpus manifest {path}: not valid JSON ({e})") from e
    if data.get("format") != MANIFEST_FORMAT:
        raise ValueError(
            f"corpus manifest {path}: format {data.get('format')!r}, expected {MANIFEST_FORMAT!r}"
        )
    if data.get("version") != MANIFEST_VERSION:
        raise ValueError(
            f"corpus manifest {path}: version {data.get('version')!r}; this code reads "
            f"version {MANIFEST_VERSION}"
        )
    for key in ("splits", "shards"):
        if key not in data:
            raise ValueError(f"corpus manifest {path}: missing {key!r}")
    data["_dir"] = str(path.parent)
    return data


def load_split_shards(manifest: dict, split: str, max_shards: int | None = None) -> ViewShard:
    """Every shard of ``split`` in a manifest, read, checked and concatenated."""
    entries = [s for s in manifest["shards"] if s["split"] == split]
    if not entries:
        have = sorted({s["split"] for s in manifest["shards"]})
        raise ValueError(f"corpus {manifest['_dir']}: no shards of split {split!r} (has {have})")
    if max_shards is not None:
        entries = entries[: int(max_shards)]
    root = Path(manifest["_dir"])
    return concatenate([read_shard(root / e["file"], expected_bytes=e["bytes"]) for e in entries])


def dataset_paths(manifest: dict, split: str) -> tuple[Path, Path]:
    """(annotation JSON, image root) of an MVOR-layout split of a corpus manifest."""
    for d in manifest.get("datasets", []):
        if d["split"] == split:
            root = Path(manifest["_dir"])
            return root / d["annotations"], root / d["root"]
    have = [d["split"] for d in manifest.get("datasets", [])]
    raise ValueError(f"corpus {manifest['_dir']}: no {split!r} dataset (has {have})")


__all__ = [
    "MANIFEST_FORMAT",
    "MANIFEST_VERSION",
    "SHARD_FORMAT",
    "SHARD_VERSION",
    "ViewShard",
    "concatenate",
    "dataset_paths",
    "keypoints_of",
    "load_split_shards",
    "read_manifest",
    "read_shard",
    "resize_view",
    "views_of_frames",
    "write_manifest",
    "write_shard",
]
