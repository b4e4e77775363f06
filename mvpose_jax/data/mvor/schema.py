"""MVOR's annotation-file conventions: image and frame ids, required keys, categories."""

from __future__ import annotations

from collections.abc import Iterable

from mvpose_jax.skeleton import DRAW_EDGES, JOINT_NAMES

__all__ = [
    "CAM_FACTOR",
    "DAY_FACTOR",
    "MVOR_NUM_POINTS3D",
    "categories",
    "image_id_of",
    "multiview_id",
    "parse_image_id",
    "required_key",
]

DAY_FACTOR = 10**10
CAM_FACTOR = 10**7
#: number of 3D points per MVOR ``keypoints3D`` entry (10 joints + 2 extra points).
MVOR_NUM_POINTS3D = 12


def image_id_of(day: int, cam: int, index: int) -> int:
    """MVOR image id of frame ``index`` of camera ``cam`` (1-based) on day ``day``."""
    if not (day >= 1 and 1 <= cam < DAY_FACTOR // CAM_FACTOR and 0 <= index < CAM_FACTOR):
        raise ValueError(f"image_id_of: bad (day, cam, index) = ({day}, {cam}, {index})")
    return int(day) * DAY_FACTOR + int(cam) * CAM_FACTOR + int(index)


def parse_image_id(image_id: int) -> tuple[int, int, int]:
    """(day, cam, index) of an MVOR image id (e.g. 20010000228 → (2, 1, 228))."""
    image_id = int(image_id)
    if image_id < DAY_FACTOR:
        raise ValueError(
            f"image id {image_id} does not follow MVOR's day*10^10 + cam*10^7 + index pattern"
        )
    return image_id // DAY_FACTOR, (image_id % DAY_FACTOR) // CAM_FACTOR, image_id % CAM_FACTOR


def multiview_id(image_ids: Iterable[int]) -> str:
    """The multi-view frame id: the image ids of cameras 1..V joined by ``"_"``."""
    return "_".join(str(int(i)) for i in image_ids)


def required_key(d: dict, key: str, where: str):
    """``d[key]``, refusing a non-object ``d`` or a missing key with ``where`` named."""
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a JSON object, got {type(d).__name__}")
    if key not in d:
        raise ValueError(f"{where}: missing key '{key}'")
    return d[key]


def categories() -> list[dict]:
    """The ``categories`` entry of an MVOR annotation file (one person category)."""
    return [
        {
            "supercategory": "person",
            "id": "1",
            "name": "person",
            "keypoints": list(JOINT_NAMES),
            "skeleton": [[a + 1, b + 1] for a, b in DRAW_EDGES],
        }
    ]
