"""The synthetic operating room: room, table, patient, equipment, clinicians, lights.

Room frame (as MVOR's ``firstCamToRoomRef``): millimetres, z up, origin at the centre of the
operating table at about table-top height; the floor is at ``cfg.room.floor_z`` (default
-1000 mm) and the table's long axis is the x axis.

Randomness: a ``numpy.random.Generator`` per frame, seeded from (seed, frame index), draws
the scene layout on the host; the renderer's sensor noise uses ``jax.random`` keys.
"""

from __future__ import annotations

import dataclasses

import ml_collections
import numpy as np

from mvpose_jax.data.synthetic import body as body_lib
from mvpose_jax.data.synthetic import poses as poses_lib
from mvpose_jax.data.synthetic.render import (
    BOX,
    Primitives,
    Room,
    Scene,
    box,
    capsule,
    ellipsoid,
    frame_from_axis,
    stack_primitives,
)
from mvpose_jax.data.synthetic.shade import MAX_LIGHTS, Lighting

#: scenery part codes (people use :data:`body.PARTS`).
SCENERY_PARTS: dict[str, int] = {
    "floor": 20,
    "ceiling": 21,
    "wall": 22,
    "table": 23,
    "drape": 24,
    "anaesthesia": 25,
    "monitor": 26,
    "instrument_table": 27,
    "iv_pole": 28,
    "c_arm": 29,
    "lamp": 30,
    "instrument": 31,
}
ROOM_PARTS = (SCENERY_PARTS["floor"], SCENERY_PARTS["ceiling"]) + (SCENERY_PARTS["wall"],) * 4

# Overlapping palettes (linear RGB): gowns, drapes and walls share blue-green-grey hues so
# colour alone does not separate people from their surroundings.
GOWN_PALETTE = np.array(
    [
        [0.16, 0.36, 0.46],
        [0.20, 0.45, 0.42],
        [0.30, 0.50, 0.62],
        [0.12, 0.25, 0.40],
        [0.35, 0.52, 0.45],
        [0.45, 0.55, 0.62],
        [0.14, 0.30, 0.28],
        [0.55, 0.62, 0.66],
        [0.26, 0.40, 0.52],
    ]
)
DRAPE_PALETTE = np.array(
    [
        [0.14, 0.32, 0.44],
        [0.18, 0.42, 0.40],
        [0.28, 0.46, 0.58],
        [0.12, 0.28, 0.35],
        [0.35, 0.50, 0.48],
    ]
)
WALL_PALETTE = np.array(
    [
        [0.45, 0.58, 0.56],
        [0.55, 0.62, 0.64],
        [0.36, 0.50, 0.52],
        [0.62, 0.66, 0.62],
        [0.40, 0.52, 0.60],
        [0.50, 0.55, 0.50],
    ]
)
FLOOR_PALETTE = np.array(
    [[0.30, 0.34, 0.34], [0.25, 0.32, 0.30], [0.38, 0.40, 0.38], [0.22, 0.27, 0.30]]
)
METAL = np.array([0.55, 0.57, 0.58])
SKIN_PALETTE = np.array(
    [
        [0.62, 0.43, 0.33],
        [0.50, 0.33, 0.24],
        [0.33, 0.21, 0.14],
        [0.70, 0.52, 0.42],
        [0.42, 0.28, 0.20],
    ]
)


@dataclasses.dataclass
class PersonSample:
    """One person of a scene (room frame, mm)."""

    joints: np.ndarray  # (10, 3)
    legs: np.ndarray  # (4, 3)
    height: float
    role: str  # "clinician" | "patient"
    instance: int  # >= 1, the instance id of its primitives
    person_id: int  # 0.. for clinicians (annotation id), -1 for the patient
    pose: str
    filled: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(10, bool))


@dataclasses.dataclass
class SceneSample:
    scene: Scene
    persons: list[PersonSample]
    lighting: Lighting


def _pick(rng, palette, jitter):
    c = palette[rng.integers(len(palette))]
    return np.clip(c * (1.0 + rng.normal(0.0, jitter, 3)), 0.0, 1.0)


def make_room(
    rng: np.random.Generator, cfg: ml_collections.ConfigDict, contain: np.ndarray | None = None
) -> Room:
    """The room shell: floor at ``cfg.room.floor_z``, table at the origin.

    Args:
      contain: optional (K, 3) points (camera centres) the walls are pushed out to enclose,
        with a 400 mm margin.
    """
    r = cfg.room
    sx = rng.uniform(*r.size_x)
    sy = rng.uniform(*r.size_y)
    ox = rng.uniform(-r.offset, r.offset)
    oy = rng.uniform(-r.offset, r.offset)
    lo = np.array([-sx / 2 + ox, -sy / 2 + oy, r.floor_z])
    hi = np.array([sx / 2 + ox, sy / 2 + oy, r.floor_z + r.height])
    if contain is not None and len(contain):
        contain = np.asarray(contain, np.float64).reshape(-1, 3)
        lo[:2] = np.minimum(lo[:2], contain[:, :2].min(0) - 400.0)
        hi[:2] = np.maximum(hi[:2], contain[:, :2].max(0) + 400.0)
    wall = _pick(rng, WALL_PALETTE, cfg.palette_jitter)
    albedo = np.stack(
        [_pick(rng, FLOOR_PALETTE, cfg.palette_jitter), np.clip(wall * 1.25, 0, 1)]
        + [np.clip(wall * (1.0 + rng.normal(0, 0.05, 3)), 0, 1) for _ in range(4)]
    )
    texture = np.array([[0.12, 300.0], [0.04, 400.0]] + [[0.05, 500.0]] * 4)
    return Room(lo, hi, albedo, texture)


def room_around(
    rig_centres: np.ndarray,
    floor_z: float,
    height: float,
    margin: float = 800.0,
    rng: np.random.Generator | None = None,
) -> Room:
    """A room shell enclosing given camera centres (V, 3) and the origin, for any rig."""
    pts = np.concatenate([rig_centres[:, :2], np.array([[-2500.0, -2500.0], [2500.0, 2500.0]])])
    lo = np.concatenate([pts.min(0) - margin, [floor_z]])
    top = max(floor_z + height, rig_centres[:, 2].max() + 300)
    hi = np.concatenate([pts.max(0) + margin, [top]])
    rng = rng or np.random.default_rng(0)
    wall = _pick(rng, WALL_PALETTE, 0.05)
    albedo = np.stack([_pick(rng, FLOOR_PALETTE, 0.05), np.clip(wall * 1.25, 0, 1)] + [wall] * 4)
    texture = np.array([[0.12, 300.0], [0.04, 400.0]] + [[0.05, 500.0]] * 4)
    return Room(lo, hi, albedo, texture)


# --------------------------------------------------------------------------------------
# equipment


def _yaw_rot(yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def operating_table(rng, cfg) -> tuple[list[dict], dict]:
    """Table top, pedestal and base; returns the items and the top geometry."""
    t = cfg.table
    length, width, top_z = rng.uniform(*t.length), rng.uniform(*t.width), t.top_z
    floor = cfg.room.floor_z
    color = _pick(rng, np.array([[0.25, 0.27, 0.30], [0.35, 0.36, 0.38]]), 0.05)
    part = SCENERY_PARTS["table"]
    items = [
        box([0, 0, top_z - 35], np.eye(3), [length / 2, width / 2, 35], albedo=color, part=part),
        box(
            [0, 0, (top_z - 70 + floor) / 2],
            np.eye(3),
            [200, 140, (top_z - 70 - floor) / 2],
            albedo=METAL * 0.7,
            part=part,
            ir_dropout=0.1,
        ),
        box([0, 0, floor + 60], np.eye(3), [450, 280, 60], albedo=METAL * 0.5, part=part),
    ]
    return items, dict(length=length, width=width, top_z=top_z)


def anaesthesia_machine(rng, cfg, at, yaw):
    floor = cfg.room.floor_z
    rot = _yaw_rot(yaw)
    hgt = rng.uniform(1250, 1500)
    col = _pick(rng, np.array([[0.75, 0.76, 0.74], [0.62, 0.66, 0.68], [0.55, 0.60, 0.55]]), 0.04)
    part = SCENERY_PARTS["anaesthesia"]
    c = np.array([at[0], at[1], floor + hgt / 2])
    items = [
        box(c, rot, [330, 280, hgt / 2], albedo=col, part=part),
        box(
            c + rot @ np.array([0, 0, hgt / 2 + 180]),
            rot,
            [260, 40, 180],
            albedo=np.array([0.04, 0.05, 0.05]),
            part=SCENERY_PARTS["monitor"],
            ir_dropout=0.6,
            texture=(0.0, 100.0),
        ),
        box(
            c + rot @ np.array([0, 300, 0.1 * hgt]), rot, [300, 30, 25], albedo=col * 0.8, part=part
        ),
    ]
    return items


def ceiling_monitor(rng, cfg, at, yaw):
    ceil = cfg.room.floor_z + cfg.room.height
    z = cfg.room.floor_z + rng.uniform(1500, 1950)
    rot = _yaw_rot(yaw)
    pole_top = np.array([at[0], at[1], ceil])
    joint = np.array([at[0], at[1], z + 450])
    arm_end = joint + rot @ np.array([rng.uniform(300, 700), 0, 0])
    part = SCENERY_PARTS["monitor"]
    return [
        capsule(pole_top, joint, 45, albedo=METAL, part=part),
        capsule(joint, arm_end, 35, albedo=METAL, part=part),
        capsule(arm_end, arm_end - np.array([0, 0, 250]), 30, albedo=METAL, part=part),
        box(
            arm_end - np.array([0, 0, 430]),
            rot,
            [40, 300, 190],
            albedo=np.array([0.03, 0.03, 0.035]),
            part=part,
            ir_dropout=0.5,
        ),
    ]


def instrument_table(rng, cfg, at, yaw):
    floor = cfg.room.floor_z
    hgt = rng.uniform(850, 1000)
    rot = _yaw_rot(yaw)
    lx, ly = rng.uniform(450, 700), rng.uniform(250, 350)
    drape = _pick(rng, DRAPE_PALETTE, cfg.palette_jitter)
    part = SCENERY_PARTS["instrument_table"]
    c = np.array([at[0], at[1], floor + hgt])
    items = [
        box(c, rot, [lx, ly, 12], albedo=drape, part=SCENERY_PARTS["drape"], texture=(0.1, 80.0)),
        box(
            c - np.array([0, 0, 150]),
            rot,
            [lx + 15, ly + 15, 140],
            albedo=drape,
            part=SCENERY_PARTS["drape"],
            texture=(0.12, 90.0),
        ),
    ]
    for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        foot = c + rot @ np.array([sx * (lx - 40), sy * (ly - 40), 0])
        items.append(
            capsule(
                foot - np.array([0, 0, 300]),
                np.array([foot[0], foot[1], floor + 30]),
                18,
                albedo=METAL,
                part=part,
                ir_dropout=0.3,
            )
        )
    for _ in range(rng.integers(2, 6)):
        p = c + rot @ np.array([rng.uniform(-lx, lx) * 0.8, rng.uniform(-ly, ly) * 0.8, 25])
        q = p + rot @ np.array([rng.uniform(-120, 120), rng.uniform(-60, 60), 0])
        items.append(
            capsule(
                p,
                q,
                rng.uniform(8, 25),
                albedo=METAL * 1.2,
                part=SCENERY_PARTS["instrument"],
                ir_dropout=0.5,
            )
        )
    return items


def iv_pole(rng, cfg, at):
    floor = cfg.room.floor_z
    top = floor + rng.uniform(1800, 2100)
    base = np.array([at[0], at[1], floor + 80])
    part = SCENERY_PARTS["iv_pole"]
    items = [
        capsule(base, np.array([at[0], at[1], top]), 14, albedo=METAL, part=part, ir_dropout=0.2)
    ]
    for k in range(4):
        ang = k * np.pi / 2 + rng.uniform(0, 0.3)
        items.append(
            capsule(
                base,
                base + np.array([np.cos(ang) * 280, np.sin(ang) * 280, -50]),
                16,
                albedo=METAL * 0.8,
                part=part,
            )
        )
    items.append(
        ellipsoid(
            [at[0] + 60, at[1], top - 180],
            np.eye(3),
            [70, 35, 110],
            albedo=np.array([0.75, 0.78, 0.78]),
            part=part,
        )
    )
    return items


def c_arm(rng, cfg, at, yaw):
    floor = cfg.room.floor_z
    rot = _yaw_rot(yaw)
    col = _pick(rng, np.array([[0.78, 0.78, 0.76], [0.70, 0.72, 0.74]]), 0.03)
    part = SCENERY_PARTS["c_arm"]
    base_c = np.array([at[0], at[1], floor + 500])
    items = [box(base_c, rot, [450, 300, 500], albedo=col, part=part)]
    centre = base_c + rot @ np.array([900, 0, 500 + rng.uniform(-100, 150)])
    radius = rng.uniform(480, 560)
    angles = np.linspace(-np.pi / 2, np.pi / 2, 7)
    pts = [centre + rot @ np.array([-radius * np.cos(a), 0, radius * np.sin(a)]) for a in angles]
    for a, b in zip(pts[:-1], pts[1:]):
        items.append(capsule(a, b, 60, albedo=col, part=part))
    items.append(capsule(base_c + rot @ np.array([300, 0, 400]), pts[3], 70, albedo=col, part=part))
    items.append(
        box(pts[0] + np.array([0, 0, -20]), rot, [180, 180, 80], albedo=col * 0.9, part=part)
    )
    items.append(
        ellipsoid(
            pts[-1] + np.array([0, 0, 40]), np.eye(3), [160, 160, 90], albedo=col * 0.9, part=part
        )
    )
    return items


def surgical_lamp(rng, cfg, at):
    ceil = cfg.room.floor_z + cfg.room.height
    z = cfg.room.floor_z + rng.uniform(2050, 2300)
    part = SCENERY_PARTS["lamp"]
    mount = np.array([at[0] + rng.uniform(-300, 300), at[1] + rng.uniform(-300, 300), ceil])
    head = np.array([at[0], at[1], z])
    tilt = frame_from_axis(np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), 1.0]))
    return [
        capsule(mount, mount - np.array([0, 0, 350]), 40, albedo=METAL, part=part),
        capsule(
            mount - np.array([0, 0, 350]), head + np.array([0, 0, 120]), 30, albedo=METAL, part=part
        ),
        ellipsoid(
            head,
            tilt,
            [330, 330, 90],
            albedo=np.array([0.82, 0.84, 0.85]),
            part=part,
            texture=(0.02, 100.0),
        ),
    ]


def _obstacle_spheres(prims: Primitives) -> np.ndarray:
    """Inner spheres (K, 4) = (x, y, z, r) approximating the capsule-type primitives."""
    idx = np.nonzero(prims.kind != BOX)[0]
    if idx.size == 0:
        return np.zeros((0, 4))
    r = prims.scale[idx].min(axis=1)
    sz = prims.scale[idx, 2]
    half = np.maximum(prims.half_length[idx] * sz + sz - r, 0.0)
    n = np.ceil(2 * half / np.maximum(r, 1.0)).astype(int) + 1
    rep = np.repeat(np.arange(idx.size), n)
    start = np.repeat(np.cumsum(n) - n, n)
    frac = np.where(n[rep] > 1, (np.arange(rep.size) - start) / np.maximum(n[rep] - 1, 1), 0.5)
    s = (2 * frac - 1) * half[rep]
    centres = prims.center[idx][rep] + prims.rotation[idx][rep][:, :, 2] * s[:, None]
    return np.concatenate([centres, r[rep][:, None]], axis=1)


def _sphere_box_overlap(spheres: np.ndarray, boxes, margin: float = 0.0) -> bool:
    """Whether any sphere (K, 4) comes within ``margin`` of any box (centre, rotation, half)."""
    centre, rot, half = boxes
    if len(spheres) == 0 or len(centre) == 0:
        return False
    local = np.einsum("bnj,bjk->bnk", spheres[None, :, :3] - centre[:, None, :], rot)
    q = np.clip(local, -half[:, None, :], half[:, None, :])
    return bool(np.any(np.linalg.norm(local - q, axis=-1) < spheres[None, :, 3] + margin))


def _spheres_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> bool:
    if len(a) == 0 or len(b) == 0:
        return False
    # Keep only the spheres of b near a's bounding box before the pairwise test.
    reach = a[:, 3].max() + b[:, 3].max() + margin
    lo, hi = a[:, :3].min(0) - reach, a[:, :3].max(0) + reach
    b = b[np.all((b[:, :3] >= lo) & (b[:, :3] <= hi), axis=1)]
    if len(b) == 0:
        return False
    d2 = ((a[:, None, :3] - b[None, :, :3]) ** 2).sum(-1)
    return bool(np.any(d2 < (a[:, None, 3] + b[None, :, 3] + margin) ** 2))


def _boxes(prims: Primitives):
    m = prims.kind == BOX
    return prims.center[m], prims.rotation[m], prims.scale[m]


class Obstacles:
    """Accumulated obstacles (inner spheres and exact boxes) for interpenetration tests."""

    def __init__(self, items: list[Primitives] = ()):
        self.spheres = np.zeros((0, 4))
        self.boxes = (np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3)))
        for p in items:
            self.add(p)

    def add(self, prims: Primitives) -> None:
        self.spheres = np.concatenate([self.spheres, _obstacle_spheres(prims)])
        self.boxes = tuple(np.concatenate([a, b]) for a, b in zip(self.boxes, _boxes(prims)))

    def hit_by(self, prims: Primitives, margin: float = 10.0) -> bool:
        """Whether ``prims`` interpenetrate the obstacles.

        Capsules and ellipsoids are approximated by chains of inscribed spheres and boxes are
        exact, so a reported contact is real and thin overlaps of surfaces may go unreported.
        """
        mine = _obstacle_spheres(prims)
        return (
            _spheres_overlap(mine, self.spheres, margin)
            or _sphere_box_overlap(mine, self.boxes, margin)
            or _sphere_box_overlap(self.spheres, _boxes(prims), margin)
        )


def collides(prims: Primitives, others: list[Primitives], margin: float = 10.0) -> bool:
    """Whether ``prims`` interpenetrate any of ``others`` (see :meth:`Obstacles.hit_by`)."""
    return Obstacles(others).hit_by(prims, margin)


# --------------------------------------------------------------------------------------
# people


def sample_appearance(rng, cfg, *, patient: bool = False) -> body_lib.Appearance:
    gown = _pick(rng, GOWN_PALETTE, cfg.palette_jitter)
    sterile = (not patient) and rng.random() < cfg.people.sterile_gown_prob
    trousers = gown if rng.random() < 0.8 else _pick(rng, GOWN_PALETTE, cfg.palette_jitter)
    cap = _pick(
        rng,
        np.concatenate([GOWN_PALETTE, [[0.7, 0.72, 0.75], [0.15, 0.2, 0.5]]]),
        cfg.palette_jitter,
    )
    skin = _pick(rng, SKIN_PALETTE, 0.05)
    gloves = (
        skin
        if patient
        else _pick(rng, np.array([[0.75, 0.70, 0.55], [0.25, 0.32, 0.6], [0.8, 0.8, 0.8]]), 0.05)
    )
    shoes = _pick(rng, np.array([[0.05, 0.05, 0.06], [0.7, 0.7, 0.7], [0.2, 0.3, 0.5]]), 0.05)
    mask = None
    if not patient and rng.random() < cfg.people.mask_prob:
        mask = _pick(rng, np.array([[0.45, 0.6, 0.7], [0.7, 0.75, 0.75], [0.3, 0.5, 0.5]]), 0.05)
    if patient:
        gown = _pick(rng, np.array([[0.6, 0.65, 0.68], [0.45, 0.55, 0.6]]), 0.05)
    return body_lib.Appearance(
        gown=gown,
        trousers=trousers,
        cap=cap,
        skin=skin,
        gloves=gloves,
        shoes=shoes,
        mask=mask,
        sterile_gown=sterile,
        long_sleeves=sterile or rng.random() < 0.25,
        texture_amp=cfg.people.texture_amp,
    )


def sample_num_people(rng, cfg) -> int:
    """Clinicians in a frame: 0 with ``cfg.people.empty_prob``, else MVOR's distribution."""
    probs = np.asarray(cfg.people.count_probs, np.float64)
    if np.any(probs < 0) or probs.sum() <= 0:
        raise ValueError(f"people.count_probs must be non-negative with a positive sum: {probs}")
    if rng.random() < cfg.people.empty_prob:
        return 0
    return int(rng.choice(np.arange(1, len(probs) + 1), p=probs / probs.sum()))


def _table_edge_point(rng, length, width, dist):
    """A point at ``dist`` from the table's rectangle and the yaw facing the table."""
    perim = 2 * (length + width)
    s = rng.uniform(0, perim)
    if s < length:
        p, n = np.array([s - length / 2, width / 2]), np.array([0.0, 1.0])
    elif s < length + width:
        p, n = np.array([length / 2, s - length - width / 2]), np.array([1.0, 0.0])
    elif s < 2 * length + width:
        p, n = np.array([s - length - width - length / 2, -width / 2]), np.array([0.0, -1.0])
    else:
        p, n = np.array([-length / 2, s - 2 * length - width - width / 2]), np.array([-1.0, 0.0])
    pos = p + n * dist
    return pos, np.rad2deg(np.arctan2(-n[1], -n[0]))


def sample_scene(
    rng: np.random.Generator,
    cfg: ml_collections.ConfigDict,
    num_people: int | None = None,
    room: Room | None = None,
    cameras: np.ndarray | None = None,
    avoid: list[Primitives] | None = None,
) -> SceneSample:
    """Draws one operating-room scene.

    Args:
      rng: the frame's random generator.
      cfg: the synthetic config (``room``, ``table``, ``equipment``, ``people``, ...).
      num_people: clinicians to place (drawn from ``cfg.people.count_probs`` when None).
      room: a fixed room shell (drawn when None).
      cameras: (V, 3) camera centres a drawn room must enclose.
      avoid: primitives (e.g. given people) that equipment must not interpenetrate.

    Raises:
      ValueError: when the requested people do not fit in the room.
    """
    if num_people is None:
        num_people = sample_num_people(rng, cfg)
    if num_people < 0:
        raise ValueError(f"sample_scene: negative number of people {num_people}")
    if num_people > cfg.people.capacity:
        raise ValueError(
            f"sample_scene: {num_people} people requested but the room holds at "
            f"most people.capacity = {cfg.people.capacity}"
        )
    room = make_room(rng, cfg, cameras) if room is None else room
    floor = float(room.lo[2])
    table_items, top = operating_table(rng, cfg)
    drape_col = _pick(rng, DRAPE_PALETTE, cfg.palette_jitter)
    scenery: list[Primitives] = [stack_primitives(table_items)]
    persons: list[PersonSample] = []
    person_prims: list[Primitives] = []
    instance = 1
    if rng.random() < cfg.patient_prob:
        ph = rng.uniform(1550, 1900)
        head_end = -1 if rng.random() < 0.5 else 1
        head_x = head_end * (top["length"] / 2 - rng.uniform(20, 120))
        skel = poses_lib.lying_skeleton(
            height=ph,
            head_at=(head_x, rng.uniform(-40, 40)),
            direction=np.array([-head_end, 0.0, 0.0]),
            up=np.array([0.0, 0.0, 1.0]),
            top_z=top["top_z"],
        )
        ap = sample_appearance(rng, cfg, patient=True)
        bp = body_lib.build_body(
            skel.joints, ap, instance=instance, floor_z=floor, height=ph, legs=skel.legs, lying=True
        )
        person_prims.append(bp)
        persons.append(PersonSample(skel.joints, skel.legs, ph, "patient", instance, -1, "lying"))
        instance += 1
        # The sterile drape covers the patient from the chest down and hangs over the sides.
        chest_x = head_x - head_end * 0.22 * ph
        end_x = -head_end * top["length"] / 2 - head_end * 80
        cx = (chest_x + end_x) / 2
        half_x = abs(end_x - chest_x) / 2
        dz_top = top["top_z"] + 0.13 * ph
        dz_bot = top["top_z"] - cfg.table.drape_drop
        scenery.append(
            stack_primitives(
                [
                    box(
                        [cx, 0.0, (dz_top + dz_bot) / 2],
                        np.eye(3),
                        [half_x, top["width"] / 2 + 90, (dz_top - dz_bot) / 2],
                        albedo=drape_col,
                        part=SCENERY_PARTS["drape"],
                        texture=(0.15, 120.0),
                    )
                ]
            )
        )
    # Equipment around the table.
    eq = cfg.equipment
    builders = []
    L, W = top["length"], top["width"]
    for _ in range(rng.integers(eq.anaesthesia[0], eq.anaesthesia[1] + 1)):
        builders.append(
            lambda: anaesthesia_machine(
                rng,
                cfg,
                (rng.choice([-1, 1]) * (L / 2 + rng.uniform(500, 1000)), rng.uniform(-800, 800)),
                rng.uniform(0, 2 * np.pi),
            )
        )
    for _ in range(rng.integers(eq.monitors[0], eq.monitors[1] + 1)):
        builders.append(
            lambda: ceiling_monitor(
                rng,
                cfg,
                (rng.uniform(-L, L) * 0.8, rng.choice([-1, 1]) * rng.uniform(700, 1600)),
                rng.uniform(0, 2 * np.pi),
            )
        )
    for _ in range(rng.integers(eq.instrument_tables[0], eq.instrument_tables[1] + 1)):
        builders.append(
            lambda: instrument_table(
                rng,
                cfg,
                _table_edge_point(rng, L, W, rng.uniform(900, 1800))[0],
                rng.uniform(0, np.pi),
            )
        )
    for _ in range(rng.integers(eq.iv_poles[0], eq.iv_poles[1] + 1)):
        builders.append(
            lambda: iv_pole(rng, cfg, _table_edge_point(rng, L, W, rng.uniform(250, 900))[0])
        )
    if rng.random() < eq.c_arm_prob:
        builders.append(
            lambda: c_arm(
                rng,
                cfg,
                (rng.uniform(-L / 3, L / 3), rng.choice([-1, 1]) * (W / 2 + 1300)),
                rng.uniform(0, 0.4) - 0.2 + np.pi / 2 * rng.choice([-1, 1]),
            )
        )
    for _ in range(rng.integers(eq.lamps[0], eq.lamps[1] + 1)):
        builders.append(
            lambda: surgical_lamp(rng, cfg, (rng.uniform(-L / 2, L / 2), rng.uniform(-W, W)))
        )
    obstacles = Obstacles(scenery + person_prims + list(avoid or []))
    for build in builders:
        for _ in range(20):
            p = stack_primitives(build())
            inside = np.all(
                (p.center[:, :2] > room.lo[:2] + 150) & (p.center[:, :2] < room.hi[:2] - 150)
            )
            if inside and not obstacles.hit_by(p, margin=30.0):
                scenery.append(p)
                obstacles.add(p)
                break
    people_obstacles = Obstacles(scenery + person_prims)
    # Clinicians.
    kinds = list(cfg.people.pose_probs.keys())
    kp = np.array([cfg.people.pose_probs[k] for k in kinds], np.float64)
    placed = 0
    tries = 0
    while placed < num_people:
        tries += 1
        if tries > cfg.people.max_tries * max(num_people, 1):
            raise ValueError(
                f"sample_scene: the room holds only {placed} of the {num_people} "
                f"requested people without interpenetration "
                f"(after {tries - 1} tries)"
            )
        kind = str(rng.choice(kinds, p=kp / kp.sum()))
        near = kind in ("leaning", "reaching", "bending", "arms_crossed") or rng.random() < 0.5
        dist = rng.uniform(280, 550) if near else rng.uniform(450, 1500)
        pos, yaw = _table_edge_point(rng, L, W, dist)
        if kind == "walking" or rng.random() < cfg.people.random_yaw_prob:
            yaw = rng.uniform(-180, 180)
        else:
            yaw += rng.normal(0, 25)
        h = float(np.clip(rng.normal(*cfg.people.height_mean_std), *cfg.people.height_range))
        params = poses_lib.sample_pose(rng, kind)
        skel = poses_lib.pose_skeleton(params, height=h, position=pos, yaw_deg=yaw, floor_z=floor)
        if np.any(skel.joints[:, :2] < room.lo[:2] + 250) or np.any(
            skel.joints[:, :2] > room.hi[:2] - 250
        ):
            continue
        if np.any(skel.joints[:, 2] > room.hi[2] - 100):
            continue
        ap = sample_appearance(rng, cfg)
        bp = body_lib.build_body(
            skel.joints, ap, instance=instance, floor_z=floor, height=h, legs=skel.legs
        )
        if people_obstacles.hit_by(bp, margin=15.0):
            continue
        people_obstacles.add(bp)
        person_prims.append(bp)
        persons.append(PersonSample(skel.joints, skel.legs, h, "clinician", instance, placed, kind))
        instance += 1
        placed += 1
    prims = Primitives.concatenate(scenery + person_prims)
    light_pos = [
        [rng.uniform(-1500, 1500), rng.uniform(-1500, 1500), room.hi[2] - 100]
        for _ in range(cfg.lighting.num_ceiling)
    ]
    intens = list(rng.uniform(*cfg.lighting.intensity, size=cfg.lighting.num_ceiling))
    for k in np.nonzero(prims.part == SCENERY_PARTS["lamp"])[0]:
        if prims.kind[k] != BOX and prims.half_length[k] == 0:
            light_pos.append(prims.center[k] - np.array([0, 0, 150]))
            intens.append(cfg.lighting.lamp_intensity)
    light_pos, intens = light_pos[:MAX_LIGHTS], intens[:MAX_LIGHTS]
    lighting = Lighting(
        ambient=float(rng.uniform(*cfg.lighting.ambient)),
        positions=np.asarray(light_pos),
        intensities=np.asarray(intens),
        falloff_mm=cfg.lighting.falloff_mm,
    )
    return SceneSample(Scene(prims, room), persons, lighting)
