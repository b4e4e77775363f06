"""The default rig: three ceiling-mounted RGB-D cameras looking at the table from three sides."""

from __future__ import annotations

import ml_collections
import numpy as np

from mvpose_jax.geometry import Rig, look_at, make_camera, make_rig


def sample_rig(rng: np.random.Generator, cfg: ml_collections.ConfigDict) -> Rig:
    """Draws a rig from ``cfg.camera`` (:mod:`~mvpose_jax.data.synthetic.config`) for
    ``cfg.image`` size.

    Placement follows MVOR's calibration: cameras 2.4–2.8 m above the floor, 2–3.5 m from
    the table horizontally, at azimuths near 156°, 34° and 103° (counter-clockwise from the
    room's +x axis, i.e. the table's long axis), looking down at the table; focal lengths
    535–540 px and principal points within a few pixels of the image centre. Camera 1 is
    the reference camera of the 3D ground truth.

    Raises:
      ValueError: on a camera below the floor or above the ceiling, or a bad image size.
    """
    c = cfg.camera
    width, height = int(cfg.image.width), int(cfg.image.height)
    if width <= 0 or height <= 0:
        raise ValueError(f"camera: bad image size {width}x{height}")
    scale = width / 640.0
    floor = float(cfg.room.floor_z)
    ceiling = floor + float(cfg.room.height)
    cams = []
    for v, az in enumerate(c.azimuths_deg):
        a = np.deg2rad(az + rng.uniform(-c.azimuth_jitter_deg, c.azimuth_jitter_deg))
        dist = rng.uniform(*c.distance)
        h = rng.uniform(*c.height)
        eye = np.array([dist * np.cos(a), dist * np.sin(a), floor + h])
        if eye[2] <= floor:
            raise ValueError(f"camera {v + 1}: height {h:.0f} mm puts it below the floor")
        if eye[2] >= ceiling:
            raise ValueError(
                f"camera {v + 1}: height {h:.0f} mm puts it above the ceiling "
                f"({cfg.room.height:.0f} mm)"
            )
        target = np.array(
            [rng.normal(0, c.target_jitter), rng.normal(0, c.target_jitter), c.target_z]
        )
        f = rng.uniform(*c.focal) * scale
        pp = (
            np.array([(width - 1) / 2, (height - 1) / 2])
            + rng.normal(0, c.principal_jitter, 2) * scale
        )
        cams.append(
            make_camera(
                [f, f * (1 + rng.normal(0, 5e-4))],
                pp,
                look_at(eye, target),
                width=width,
                height=height,
            )
        )
    return make_rig(cams)


def scale_rig(rig: Rig, width: int, height: int) -> Rig:
    """The same cameras at another image size (intrinsics scaled per axis)."""
    h0, w0 = rig.image_size
    sx, sy = width / w0, height / h0
    cams = []
    for v in range(rig.num_views):
        cam = rig.camera(v)
        f = np.asarray(cam.focal, np.float64) * [sx, sy]
        p = (np.asarray(cam.principal, np.float64) + 0.5) * [sx, sy] - 0.5
        cams.append(
            make_camera(
                f,
                p,
                np.asarray(cam.cam_from_world, np.float64),
                dist=np.asarray(cam.dist),
                width=width,
                height=height,
            )
        )
    return make_rig(cams, world_from_ref=np.asarray(rig.world_from_ref, np.float64))
