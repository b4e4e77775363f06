"""The synthetic operating room's scenes: room, table, patient, equipment, clinicians, lights."""

from __future__ import annotations

import dataclasses

import ml_collections
import numpy as np

from mvpose_jax.data.synthetic import body as body_lib
from mvpose_jax.data.synthetic import poses as poses_lib
from mvpose_jax.data.synthetic.equipment import (
    equipment_builders,
    operating_table,
    table_edge_point,
)
from mvpose_jax.data.synthetic.obstacles import Obstacles
from mvpose_jax.data.synthetic.palette import (
    DRAPE_PALETTE,
    FLOOR_PALETTE,
    GOWN_PALETTE,
    ROOM_PARTS,
    SCENERY_PARTS,
    SKIN_PALETTE,
    WALL_PALETTE,
)
from mvpose_jax.data.synthetic.palette import pick_colour as _pick
from mvpose_jax.data.synthetic.primitives import (
    BOX,
    Primitives,
    Room,
    Scene,
    box,
    stack_primitives,
)
from mvpose_jax.data.synthetic.shade import MAX_LIGHTS, Lighting

__all__ = [
    "ROOM_PARTS",
    "SCENERY_PARTS",
    "Lighting",
    "PersonSample",
    "SceneSample",
    "make_room",
    "room_around",
    "sample_appearance",
    "sample_num_people",
    "sample_scene",
]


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


def sample_scene(
    rng: np.random.Generator,
    cfg: ml_collections.ConfigDict,
    num_people: int | None = None,
    room: Room | None = None,
    cameras: np.ndarray | None = None,
    avoid: list[Primitives] | None = None,
) -> SceneSample:
    """Draws one operating-room scene.

    The room frame is MVOR's (``firstCamToRoomRef``): millimetres, z up, origin at the
    centre of the operating table at about table-top height, the floor at
    ``cfg.room.floor_z`` and the table's long axis along x. ``rng`` (one per frame, seeded
    from (seed, frame index)) draws the whole layout on the host.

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
    if rng.random() < cfg.patient_prob:
        patient, bp, drape = _patient(rng, cfg, top, floor, drape_col, instance=1)
        person_prims.append(bp)
        persons.append(patient)
        scenery.append(drape)
    builders = equipment_builders(rng, cfg, top["length"], top["width"])
    scenery += _placed_equipment(
        builders, room, Obstacles(scenery + person_prims + list(avoid or []))
    )
    clinicians, clinician_prims = _clinicians(
        rng, cfg, room, top, num_people, Obstacles(scenery + person_prims), len(persons) + 1
    )
    persons += clinicians
    person_prims += clinician_prims
    prims = Primitives.concatenate(scenery + person_prims)
    return SceneSample(Scene(prims, room), persons, _lighting(rng, cfg, room, prims))


def _patient(rng, cfg, top: dict, floor: float, drape_col, *, instance: int):
    """The patient lying on the table: (PersonSample, body primitives, drape primitives)."""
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
    patient = PersonSample(skel.joints, skel.legs, ph, "patient", instance, -1, "lying")
    # The sterile drape covers the patient from the chest down and hangs over the sides.
    chest_x = head_x - head_end * 0.22 * ph
    end_x = -head_end * top["length"] / 2 - head_end * 80
    cx = (chest_x + end_x) / 2
    half_x = abs(end_x - chest_x) / 2
    dz_top = top["top_z"] + 0.13 * ph
    dz_bot = top["top_z"] - cfg.table.drape_drop
    drape = stack_primitives(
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
    return patient, bp, drape


def _placed_equipment(builders: list, room: Room, obstacles: Obstacles) -> list[Primitives]:
    """Each builder's item at its first of 20 tries that lies inside the room and clear of
    ``obstacles`` (which then include it); items that never fit are left out."""
    placed = []
    for build in builders:
        for _ in range(20):
            p = stack_primitives(build())
            inside = np.all(
                (p.center[:, :2] > room.lo[:2] + 150) & (p.center[:, :2] < room.hi[:2] - 150)
            )
            if inside and not obstacles.hit_by(p, margin=30.0):
                placed.append(p)
                obstacles.add(p)
                break
    return placed


def _clinicians(
    rng, cfg, room: Room, top: dict, num_people: int, obstacles: Obstacles, instance: int
) -> tuple[list[PersonSample], list[Primitives]]:
    """``num_people`` clinicians in sampled poses around the table, clear of ``obstacles``
    and of each other; their instance ids count up from ``instance``.

    Raises:
      ValueError: when they do not fit after ``cfg.people.max_tries`` tries per person.
    """
    floor = float(room.lo[2])
    L, W = top["length"], top["width"]
    persons: list[PersonSample] = []
    person_prims: list[Primitives] = []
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
        pos, yaw = table_edge_point(rng, L, W, dist)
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
        if obstacles.hit_by(bp, margin=15.0):
            continue
        obstacles.add(bp)
        person_prims.append(bp)
        persons.append(PersonSample(skel.joints, skel.legs, h, "clinician", instance, placed, kind))
        instance += 1
        placed += 1
    return persons, person_prims


def _lighting(rng, cfg, room: Room, prims: Primitives) -> Lighting:
    """Ceiling lights at random places under the ceiling, a light under every lamp head."""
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
    return lighting
