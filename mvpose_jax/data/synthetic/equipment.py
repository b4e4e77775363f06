"""The equipment of the synthetic operating room: table, anaesthesia, monitors, lamps, ..."""

from __future__ import annotations

import numpy as np

from mvpose_jax.data.synthetic.palette import DRAPE_PALETTE, METAL, SCENERY_PARTS
from mvpose_jax.data.synthetic.palette import pick_colour as _pick
from mvpose_jax.data.synthetic.primitives import box, capsule, ellipsoid, frame_from_axis

__all__ = [
    "anaesthesia_machine",
    "c_arm",
    "ceiling_monitor",
    "equipment_builders",
    "instrument_table",
    "iv_pole",
    "operating_table",
    "surgical_lamp",
    "table_edge_point",
]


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


def table_edge_point(rng, length, width, dist):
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


def equipment_builders(rng, cfg, length: float, width: float) -> list:
    """Builders (callables returning primitive dicts) of the equipment around a table of
    ``length`` x ``width`` mm: the counts are drawn now from ``cfg.equipment``, the placement
    and shape of each item when its builder is called (again for every placement try)."""
    eq = cfg.equipment
    builders = []
    L, W = length, width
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
                table_edge_point(rng, L, W, rng.uniform(900, 1800))[0],
                rng.uniform(0, np.pi),
            )
        )
    for _ in range(rng.integers(eq.iv_poles[0], eq.iv_poles[1] + 1)):
        builders.append(
            lambda: iv_pole(rng, cfg, table_edge_point(rng, L, W, rng.uniform(250, 900))[0])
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
    return builders
