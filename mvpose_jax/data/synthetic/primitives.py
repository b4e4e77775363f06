"""The scene description of the synthetic renderer: capsules, ellipsoids, boxes, a room shell."""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = [
    "BOX",
    "CAPSULE",
    "ID_BITS",
    "MAX_PRIMITIVES",
    "ROOM_FACES",
    "Primitives",
    "Room",
    "Scene",
    "box",
    "capsule",
    "cross3",
    "ellipsoid",
    "frame_from_axis",
    "pad_primitives",
    "stack_primitives",
]

CAPSULE = 0
BOX = 1
#: bits of the renderer's packed hit keys that hold the primitive id (id 0 = room shell).
ID_BITS = 9
#: the largest number of primitives a scene may hold (ids 1..MAX_PRIMITIVES).
MAX_PRIMITIVES = 2**ID_BITS - 1
#: room shell faces, in the order of :attr:`Room.albedo`.
ROOM_FACES = ("floor", "ceiling", "wall_x_lo", "wall_x_hi", "wall_y_lo", "wall_y_hi")


@dataclasses.dataclass
class Primitives:
    """A host-side (NumPy) list of P primitives in the room frame.

    Every primitive lives in its own local frame: a room point ``p`` (mm) maps to the
    canonical point ``q = diag(1/s) R^T (p - c)`` with centre ``c``, rotation ``R`` (columns =
    local axes in room coordinates) and scale ``s``. Canonical shapes: :data:`CAPSULE`, the
    points within distance 1 of the segment ``{(0, 0, z) : |z| <= L}`` (``L = 0``: the unit
    sphere, i.e. an ellipsoid of radii ``s``; ``s = (r, r, r)``: a round capsule of radius
    ``r`` whose axis has half-length ``L * r``); :data:`BOX`, the cube ``|q_i| <= 1``, i.e. a
    box of half-extents ``s``.

    Attributes:
      kind: (P,) int32, :data:`CAPSULE` or :data:`BOX`.
      center: (P, 3) float, mm.
      rotation: (P, 3, 3) float; columns are the local axes in room coordinates.
      scale: (P, 3) float, mm (radii of an ellipsoid/capsule, half-extents of a box).
      half_length: (P,) float, capsule axis half-length in units of ``scale[2]`` (0 for
        ellipsoids and boxes).
      albedo: (P, 3) float in [0, 1], linear RGB.
      instance: (P,) int32, 0 for scenery, k >= 1 for the k-th person of the scene.
      part: (P,) int32, a code of :data:`mvpose_jax.data.synthetic.body.PARTS` or the
        scenery codes of :mod:`mvpose_jax.data.synthetic.scene`.
      texture: (P, 2) float, (amplitude in [0, 1], period in mm) of the procedural texture.
      ir_dropout: (P,) float in [0, 1], probability that the depth sensor returns no
        reading on this surface (dark, shiny or IR-absorbing materials).
    """

    kind: np.ndarray
    center: np.ndarray
    rotation: np.ndarray
    scale: np.ndarray
    half_length: np.ndarray
    albedo: np.ndarray
    instance: np.ndarray
    part: np.ndarray
    texture: np.ndarray
    ir_dropout: np.ndarray

    def __len__(self) -> int:
        return int(self.kind.shape[0])

    @staticmethod
    def empty() -> Primitives:
        return Primitives(
            kind=np.zeros(0, np.int32),
            center=np.zeros((0, 3)),
            rotation=np.zeros((0, 3, 3)),
            scale=np.zeros((0, 3)),
            half_length=np.zeros(0),
            albedo=np.zeros((0, 3)),
            instance=np.zeros(0, np.int32),
            part=np.zeros(0, np.int32),
            texture=np.zeros((0, 2)),
            ir_dropout=np.zeros(0),
        )

    @staticmethod
    def concatenate(items: list[Primitives]) -> Primitives:
        items = [p for p in items if len(p)]
        if not items:
            return Primitives.empty()
        fields = [f.name for f in dataclasses.fields(Primitives)]
        return Primitives(**{f: np.concatenate([getattr(p, f) for p in items]) for f in fields})

    def validate(self) -> None:
        """Raises ValueError on shapes, non-finite values or degenerate primitives."""
        p = len(self)
        shapes = dict(
            kind=(p,),
            center=(p, 3),
            rotation=(p, 3, 3),
            scale=(p, 3),
            half_length=(p,),
            albedo=(p, 3),
            instance=(p,),
            part=(p,),
            texture=(p, 2),
            ir_dropout=(p,),
        )
        for name, shape in shapes.items():
            arr = np.asarray(getattr(self, name))
            if arr.shape != shape:
                raise ValueError(f"Primitives.{name}: expected shape {shape}, got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"Primitives.{name}: non-finite values")
        if p > MAX_PRIMITIVES:
            raise ValueError(
                f"Primitives: {p} primitives, the renderer holds at most {MAX_PRIMITIVES}"
            )
        if np.any(self.scale <= 0):
            bad = int(np.argwhere(np.any(self.scale <= 0, axis=1))[0, 0])
            raise ValueError(
                f"Primitives: primitive {bad} has a non-positive scale {self.scale[bad].tolist()}"
            )
        if not np.all(np.isin(self.kind, (CAPSULE, BOX))):
            raise ValueError(f"Primitives.kind: unknown kinds {np.unique(self.kind).tolist()}")
        if np.any(self.half_length < 0):
            raise ValueError("Primitives.half_length: negative values")
        ortho = np.einsum("pji,pjk->pik", self.rotation, self.rotation)
        if p and not np.allclose(ortho, np.eye(3), atol=1e-4):
            raise ValueError("Primitives.rotation: matrices are not orthonormal")


def capsule(a, b, radius: float, **attrs) -> dict:
    """Arguments of one round capsule from segment ``a``–``b`` (room mm) and ``radius`` mm."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    axis = b - a
    length = float(np.linalg.norm(axis))
    rot = frame_from_axis(axis if length > 1e-9 else np.array([0.0, 0.0, 1.0]))
    return dict(
        kind=CAPSULE,
        center=(a + b) / 2,
        rotation=rot,
        scale=np.full(3, float(radius)),
        half_length=length / 2 / float(radius),
        **attrs,
    )


def ellipsoid(center, rotation, radii, **attrs) -> dict:
    """Arguments of one ellipsoid (radii (3,) mm along the columns of ``rotation``)."""
    return _oriented(CAPSULE, center, rotation, radii, attrs)


def box(center, rotation, half_extents, **attrs) -> dict:
    """Arguments of one oriented box (half-extents (3,) mm along the columns of ``rotation``)."""
    return _oriented(BOX, center, rotation, half_extents, attrs)


def _oriented(kind: int, center, rotation, scale, attrs: dict) -> dict:
    return dict(
        kind=kind,
        center=np.asarray(center, np.float64),
        rotation=np.asarray(rotation, np.float64),
        scale=np.asarray(scale, np.float64),
        half_length=0.0,
        **attrs,
    )


def stack_primitives(
    items: list[dict],
    *,
    albedo=(0.5, 0.5, 0.5),
    instance: int = 0,
    part: int = 0,
    texture=(0.0, 100.0),
    ir_dropout: float = 0.0,
) -> Primitives:
    """Builds :class:`Primitives` from :func:`capsule`, :func:`ellipsoid` and :func:`box` dicts.

    Attributes missing from a dict take the keyword defaults.
    """
    if not items:
        return Primitives.empty()
    get = lambda d, k, default: d.get(k, default)
    return Primitives(
        kind=np.array([d["kind"] for d in items], np.int32),
        center=np.stack([d["center"] for d in items]).astype(np.float64),
        rotation=np.stack([d["rotation"] for d in items]).astype(np.float64),
        scale=np.stack([d["scale"] for d in items]).astype(np.float64),
        half_length=np.array([d["half_length"] for d in items], np.float64),
        albedo=np.array([get(d, "albedo", albedo) for d in items], np.float64),
        instance=np.array([get(d, "instance", instance) for d in items], np.int32),
        part=np.array([get(d, "part", part) for d in items], np.int32),
        texture=np.array([get(d, "texture", texture) for d in items], np.float64),
        ir_dropout=np.array([get(d, "ir_dropout", ir_dropout) for d in items], np.float64),
    )


def cross3(a, b) -> np.ndarray:
    """Cross product of two 3-vectors (much cheaper than ``np.cross`` for single vectors)."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]],
        np.float64,
    )


def frame_from_axis(axis) -> np.ndarray:
    """A rotation (3, 3) whose third column is ``axis`` normalised."""
    z = np.asarray(axis, np.float64)
    z = z / np.linalg.norm(z)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = cross3(helper, z)
    x /= np.linalg.norm(x)
    y = cross3(z, x)
    return np.stack([x, y, z], axis=1)


@dataclasses.dataclass
class Room:
    """An axis-aligned room shell seen from inside.

    Attributes:
      lo, hi: (3,) room-frame corners, mm (``lo[2]`` is the floor, ``hi[2]`` the ceiling).
      albedo: (6, 3) linear RGB per face, order :data:`ROOM_FACES`.
      texture: (6, 2) (amplitude, period mm) per face.
    """

    lo: np.ndarray
    hi: np.ndarray
    albedo: np.ndarray
    texture: np.ndarray

    def validate(self) -> None:
        lo, hi = np.asarray(self.lo, float), np.asarray(self.hi, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(lo + hi)):
            raise ValueError(f"Room: lo/hi must be finite 3-vectors, got {lo} and {hi}")
        if np.any(hi - lo < 100.0):
            raise ValueError(f"Room: every side must be at least 100 mm, got lo={lo}, hi={hi}")
        if np.asarray(self.albedo).shape != (6, 3) or np.asarray(self.texture).shape != (6, 2):
            raise ValueError("Room: albedo must be (6, 3) and texture (6, 2)")


@dataclasses.dataclass
class Scene:
    """Everything the renderer draws: primitives and an optional room shell."""

    primitives: Primitives
    room: Room | None = None

    def validate(self) -> None:
        self.primitives.validate()
        if self.room is not None:
            self.room.validate()


def pad_primitives(prims: Primitives, size: int = MAX_PRIMITIVES) -> Primitives:
    """Pads to ``size`` primitives (unit spheres far below the floor, never listed in a pair)
    so that every jitted function sees one shape and compiles once."""
    n = len(prims)
    if n > size:
        raise ValueError(f"pad_primitives: {n} primitives exceed {size}")
    k = size - n
    filler = Primitives(
        kind=np.zeros(k, np.int32),
        center=np.tile([0.0, 0.0, -1e6], (k, 1)),
        rotation=np.tile(np.eye(3), (k, 1, 1)),
        scale=np.ones((k, 3)),
        half_length=np.zeros(k),
        albedo=np.zeros((k, 3)),
        instance=np.zeros(k, np.int32),
        part=np.zeros(k, np.int32),
        texture=np.zeros((k, 2)),
        ir_dropout=np.zeros(k),
    )
    return Primitives.concatenate([prims, filler])
