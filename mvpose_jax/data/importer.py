"""Importing a recording of one's own calibrated RGB-D cameras into the MVOR layout."""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys
from collections.abc import Sequence
from pathlib import Path

import cv2
import jax
import numpy as np
from tqdm import tqdm

from mvpose_jax import geometry
from mvpose_jax.data.camera_file import CameraSpec, read_camera_file, rig_from_specs
from mvpose_jax.data.mvor import CAM_FACTOR, MVORWriter, image_id_of, multiview_id
from mvpose_jax.data.types import MultiViewFrame

__all__ = [
    "CameraSpec",
    "ImportResult",
    "import_recording",
    "list_recording",
    "main",
    "read_camera_file",
    "rig_from_specs",
]

_COLOR_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
_DEPTH_EXTENSIONS = (".png", ".tif", ".tiff", ".npy")
_MAX_DEPTH_MM = np.iinfo(np.uint16).max


@dataclasses.dataclass(frozen=True)
class ImportResult:
    """What :func:`import_recording` wrote.

    Attributes:
      annotations: the annotation JSON (``load_mvor(annotations, root=root)`` opens it).
      root: the dataset root.
      num_frames: multi-view frames written.
      cameras: camera names, in MVOR camera order (cam1, cam2, ...).
      undistorted: whether the images were resampled to the pinhole model.
      depth_invalid: per camera, depth pixels set to 0 because they were out of range
        (negative, non-finite or beyond 65535 mm after scaling).
    """

    annotations: Path
    root: Path
    num_frames: int
    cameras: tuple[str, ...]
    undistorted: bool
    depth_invalid: tuple[int, ...]


# ----------------------------------------------------------------------------- images


def _natural_key(name: str):
    return [int(p) if p.isdigit() else p.lower() for p in re.split(r"(\d+)", name)]


def _files(folder: Path, extensions: tuple[str, ...], what: str) -> list[Path]:
    if not folder.is_dir():
        raise FileNotFoundError(f"{what} folder not found: {folder}")
    out = [
        p
        for p in folder.iterdir()
        if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in extensions
    ]
    if not out:
        raise ValueError(f"{folder}: no {what} images ({', '.join(extensions)})")
    return sorted(out, key=lambda p: _natural_key(p.name))


def list_recording(images: str | Path, names: Sequence[str]) -> list[list[tuple[Path, Path]]]:
    """The (colour, depth) file pairs of every camera: ``pairs[v][k]`` is frame k of camera
    ``names[v]`` (pairing rules: docs/data.md).

    Raises:
      FileNotFoundError: naming a missing camera, colour or depth folder.
      ValueError: when a camera's colour and depth counts differ, or cameras have
        different numbers of frames.
    """
    images = Path(images)
    if not images.is_dir():
        raise FileNotFoundError(f"images folder not found: {images}")
    pairs = []
    for name in names:
        cam = images / name
        if not cam.is_dir():
            present = sorted(p.name for p in images.iterdir() if p.is_dir())
            raise FileNotFoundError(
                f"camera {name!r} of the camera file has no folder {cam} (folders there: {present})"
            )
        color = _files(cam / "color", _COLOR_EXTENSIONS, "colour")
        depth = _files(cam / "depth", _DEPTH_EXTENSIONS, "depth")
        if len(color) != len(depth):
            raise ValueError(
                f"camera {name!r}: {len(color)} colour images in {cam / 'color'} but "
                f"{len(depth)} depth images in {cam / 'depth'}; they pair one to one"
            )
        pairs.append(list(zip(color, depth)))
    counts = {name: len(p) for name, p in zip(names, pairs)}
    if len(set(counts.values())) != 1:
        raise ValueError(
            f"the cameras have different numbers of frames {counts}; frame k of every camera "
            f"forms multi-view frame k"
        )
    return pairs


def _read_color(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"cannot decode colour image {path}")
    if img.dtype != np.uint8:
        raise ValueError(f"colour image {path}: expected 8 bits per channel, got {img.dtype}")
    if img.ndim == 2:
        return np.repeat(img[..., None], 3, axis=-1)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        return np.ascontiguousarray(img[..., 2::-1])  # BGR(A) -> RGB
    raise ValueError(f"colour image {path}: expected 1, 3 or 4 channels, got shape {img.shape}")


def _read_depth_raw(path: Path) -> np.ndarray:
    if path.suffix.lower() == ".npy":
        try:
            img = np.load(path, allow_pickle=False)
        except ValueError as err:
            raise ValueError(f"cannot read depth array {path}: {err}") from None
    else:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError(f"cannot decode depth image {path}")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim != 2 or not (np.issubdtype(img.dtype, np.integer) or img.dtype.kind == "f"):
        raise ValueError(
            f"depth image {path}: expected one channel of numbers, got {img.dtype} {img.shape}"
        )
    return img


def depth_to_mm(raw: np.ndarray, depth_scale: float) -> tuple[np.ndarray, int]:
    """(uint16 millimetres, count of readings set to 0 as out of range) of a depth image.

    Values times ``depth_scale`` are rounded; zero stays zero; negative, non-finite and
    > 65535 mm values become 0 (no reading).
    """
    mm = np.asarray(raw, np.float64) * float(depth_scale)
    with np.errstate(invalid="ignore"):
        bad = ~np.isfinite(mm) | (mm < 0) | (np.round(mm) > _MAX_DEPTH_MM)
    out = np.where(bad, 0.0, np.round(np.nan_to_num(mm)))
    return out.astype(np.uint16), int(bad.sum())


_undistort = jax.jit(geometry.undistort_image, static_argnames=("order",))


# ----------------------------------------------------------------------------- import


def import_recording(
    images: str | Path,
    cameras: str | Path,
    out: str | Path,
    *,
    day: int = 1,
    keep_distortion: bool = False,
    annotation_file: str = "annotations/mvor.json",
    progress: bool = False,
) -> ImportResult:
    """Writes a recording of calibrated RGB-D cameras as an MVOR-layout dataset.

    The input layout, the camera file, the room frame, undistortion and depth rescaling:
    docs/data.md ("Your own cameras").

    Args:
      images: the input folder (``DIR/<camera>/{color,depth}/``).
      cameras: the camera file (JSON or YAML, OpenCV conventions).
      out: the dataset root to create (``out/dayD`` and the annotation file must not exist).
      day: the recording day of every frame (MVOR's ``day_id``, part of the image ids).
      keep_distortion: copy the images as they are and store the distortion; by default
        the images are undistorted to the pinhole model and the distortion written is 0.
      annotation_file: the annotation JSON's path relative to ``out``.
      progress: show a progress bar.

    Returns:
      An :class:`ImportResult`.

    Raises:
      FileNotFoundError: naming a missing file or folder.
      ValueError: naming the file (and key) of anything malformed: the camera file, image
        sizes that differ from the camera's or between colour and depth, unreadable images.
    """
    specs, room = read_camera_file(cameras)
    out = Path(out)
    if not (isinstance(day, (int, np.integer)) and day >= 1):
        raise ValueError(f"day must be an integer >= 1, got {day!r}")
    ann_path = out / annotation_file
    for existing in (out / f"day{day}", ann_path):
        if existing.exists():
            raise ValueError(f"{existing} exists already; give an empty --out or another --day")
    pairs = list_recording(images, [s.name for s in specs])
    num_frames = len(pairs[0])
    if num_frames >= CAM_FACTOR:
        raise ValueError(f"{num_frames} frames; MVOR's image ids allow at most {CAM_FACTOR - 1}")
    first = _read_color(pairs[0][0][0])
    rig = rig_from_specs(
        specs, room, (first.shape[1], first.shape[0]), keep_distortion=keep_distortion
    )
    lens = rig_from_specs(specs, room, (first.shape[1], first.shape[0]), keep_distortion=True)
    undistort = not keep_distortion and any(np.any(s.dist != 0) for s in specs)
    invalid = [0] * len(specs)
    info = {
        "description": f"imported by mvpose_jax.data.importer from {Path(images)} with "
        f"cameras {Path(cameras)}",
        "cameras": [s.name for s in specs],
        "undistorted": bool(undistort),
    }
    frames = range(num_frames)
    if progress:
        frames = tqdm(frames, desc="importing frames", unit="frame")
    with MVORWriter(out, annotation_file=annotation_file, info=info) as writer:
        for k in frames:
            color, depth = _frame_images(
                [p[k] for p in pairs],
                specs,
                rig,
                lens if undistort else None,
                invalid,
                first if k == 0 else None,
            )
            ids = tuple(image_id_of(day, v + 1, k) for v in range(len(specs)))
            writer.add(MultiViewFrame(multiview_id(ids), ids, day, rig, color=color, depth=depth))
    return ImportResult(
        ann_path, out, num_frames, tuple(s.name for s in specs), bool(undistort), tuple(invalid)
    )


def _frame_images(
    files: list[tuple[Path, Path]],
    specs: Sequence[CameraSpec],
    rig: geometry.Rig,
    lens: geometry.Rig | None,
    invalid: list[int],
    first_color: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """The (V, H, W, 3) uint8 colour and (V, H, W) uint16 mm depth of one multi-view frame.

    Args:
      files: per camera the (colour, depth) files of the frame.
      specs: the cameras.
      rig: the written rig (its image size is every image's).
      lens: the rig with the lens distortion, to undistort with; None to copy the images.
      invalid: per camera, the count of out-of-range depth readings, increased here.
      first_color: camera 1's colour image when it was read already.
    """
    H, W = rig.image_size
    color = np.zeros((len(specs), H, W, 3), np.uint8)
    depth = np.zeros((len(specs), H, W), np.uint16)
    for v, spec in enumerate(specs):
        cpath, dpath = files[v]
        c = first_color if v == 0 and first_color is not None else _read_color(cpath)
        raw = _read_depth_raw(dpath)
        if c.shape[:2] != (H, W):
            raise ValueError(
                f"colour image {cpath}: size {c.shape[1]}x{c.shape[0]}, but camera "
                f"{spec.name!r} is {W}x{H}"
            )
        if raw.shape != (H, W):
            raise ValueError(
                f"depth image {dpath}: size {raw.shape[1]}x{raw.shape[0]}, but its "
                f"colour image {cpath.name} is {W}x{H}; depth must be registered to "
                f"the colour image (same size, pixel for pixel)"
            )
        d, n_bad = depth_to_mm(raw, spec.depth_scale)
        invalid[v] += n_bad
        if lens is not None and np.any(spec.dist != 0):
            cam = lens.camera(v)
            c = np.asarray(_undistort(cam, c, order=1))
            d = np.asarray(_undistort(cam, d, order=0))
        color[v], depth[v] = c, d
    return color, depth


# ----------------------------------------------------------------------------- CLI


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m mvpose_jax.data.importer",
        description="Import colour + depth images of calibrated cameras into the MVOR layout "
        "(input layout and camera file: docs/data.md).",
    )
    parser.add_argument("--images", required=True, help="DIR with <camera>/color and /depth")
    parser.add_argument("--cameras", required=True, help="camera file (JSON or YAML)")
    parser.add_argument("--out", required=True, help="dataset root to create")
    parser.add_argument("--day", type=int, default=1, help="recording day of the frames")
    parser.add_argument(
        "--keep-distortion",
        action="store_true",
        help="copy the images and store the distortion instead of undistorting them",
    )
    parser.add_argument("--annotation-file", default="annotations/mvor.json")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    try:
        res = import_recording(
            args.images,
            args.cameras,
            args.out,
            day=args.day,
            keep_distortion=args.keep_distortion,
            annotation_file=args.annotation_file,
            progress=not args.quiet,
        )
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(
        f"wrote {res.num_frames} frames of {len(res.cameras)} cameras "
        f"({', '.join(f'cam{v + 1}={n}' for v, n in enumerate(res.cameras))}) to {res.root}"
        f"{' (undistorted)' if res.undistorted else ''}\nannotations: {res.annotations}"
    )
    for name, n in zip(res.cameras, res.depth_invalid):
        if n:
            print(f"camera {name!r}: {n} depth readings out of range were set to 0")
    return 0


if __name__ == "__main__":
    sys.exit(main())
