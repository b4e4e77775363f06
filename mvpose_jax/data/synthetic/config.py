"""Settings of the synthetic operating room: scene, cameras, lights, sensor, annotation."""

from __future__ import annotations

import ml_collections

__all__ = ["get_config"]


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    """The generator's settings: 640 x 480 images, MVOR's people and rig distributions.

    ``arg="smoke"`` shrinks images to 160 x 120 and the scene to little equipment, for tests
    and CI. The module is also a config file for ``ml_collections.config_flags`` (the
    command line's default ``--config``), so it imports nothing of the package. Long, and
    kept whole: a declaration of settings, read top to bottom.
    """
    c = ml_collections.ConfigDict()
    c.seed = 0
    c.frames = 100
    c.days = 1
    c.image = ml_collections.ConfigDict(dict(width=640, height=480))
    c.palette_jitter = 0.12

    c.room = ml_collections.ConfigDict(
        dict(
            floor_z=-1000.0,  # mm; the room origin is the table centre near its top
            height=3000.0,  # floor to ceiling, mm
            size_x=(6500.0, 8500.0),
            size_y=(6000.0, 8000.0),
            offset=600.0,  # how far the table may sit off the room centre, mm
        )
    )
    c.table = ml_collections.ConfigDict(
        dict(length=(1900.0, 2150.0), width=(500.0, 600.0), top_z=-80.0, drape_drop=380.0)
    )
    c.patient_prob = 0.9
    c.equipment = ml_collections.ConfigDict(
        dict(
            anaesthesia=(1, 1),
            monitors=(1, 2),
            instrument_tables=(1, 3),
            iv_poles=(1, 2),
            c_arm_prob=0.35,
            lamps=(1, 2),
        )
    )

    c.people = ml_collections.ConfigDict(
        dict(
            # MVOR's distribution of clinicians per frame with people (1, 2, 3, then >= 4: 4 %).
            count_probs=(0.50, 0.35, 0.11, 0.02, 0.01, 0.007, 0.003),
            empty_prob=0.0,
            capacity=12,
            max_tries=200,
            height_range=(1550.0, 1950.0),
            height_mean_std=(1740.0, 90.0),
            pose_probs=ml_collections.ConfigDict(
                dict(
                    standing=0.25,
                    leaning=0.2,
                    reaching=0.15,
                    arms_raised=0.07,
                    arms_crossed=0.1,
                    bending=0.08,
                    walking=0.15,
                )
            ),
            random_yaw_prob=0.15,
            sterile_gown_prob=0.45,
            mask_prob=0.75,
            texture_amp=0.08,
        )
    )

    c.camera = ml_collections.ConfigDict(
        dict(
            azimuths_deg=(156.0, 34.0, 103.0),
            azimuth_jitter_deg=15.0,
            distance=(2000.0, 3300.0),
            height=(2400.0, 2800.0),  # above the floor, mm
            target_z=-350.0,
            target_jitter=250.0,
            focal=(535.0, 540.0),
            principal_jitter=4.0,
        )
    )

    c.lighting = ml_collections.ConfigDict(
        dict(
            ambient=(0.12, 0.22),
            num_ceiling=3,
            intensity=(0.12, 0.25),
            lamp_intensity=0.2,
            falloff_mm=3000.0,
        )
    )

    c.render = ml_collections.ConfigDict(
        dict(
            tile=16,
            # False: shading normals from depth-image gradients (about a third cheaper per
            # pixel, wrong only across depth edges); True: analytic normals of the primitives.
            exact_normals=False,
        )
    )

    c.sensor = ml_collections.ConfigDict()
    c.sensor.depth = ml_collections.ConfigDict(
        dict(
            enabled=True,
            noise=True,
            quantize=True,
            edge_holes=True,
            shadow_holes=True,
            grazing_holes=True,
            dark_holes=True,
            range_limit=True,
            noise_coeff=1.5e-6,  # sigma = noise_coeff * z^2, z in mm
            baseline_mm=75.0,
            subpixel=8.0,
            edge_jump_mm=40.0,
            edge_jump_rel=0.02,
            edge_prob=0.7,
            shadow_max_px=10.0,
            grazing_deg=78.0,
            grazing_prob=0.8,
            dark_luma=0.05,
            dark_prob=0.7,
            min_range_mm=500.0,
            max_range_mm=6500.0,
        )
    )
    c.sensor.color = ml_collections.ConfigDict(
        dict(
            enabled=True,
            exposure=True,
            blur=True,
            noise=True,
            exposure_sigma=0.15,
            white_balance_sigma=0.04,
            blur_sigma=0.7,
            noise_sigma=0.015,
        )
    )

    c.annotation = ml_collections.ConfigDict(
        dict(
            visibility_tol_mm=150.0,  # a joint is visible when the first hit along its ray is
            # its own person, at most this far in front of it
            min_pixels=150,  # visible pixels (at 640 x 480) for a 2D annotation
        )
    )

    c.mvor = ml_collections.ConfigDict(
        dict(
            floor_z=float("nan"),  # MVOR room-frame floor; NaN: estimated from the skeletons
            patient=True,
            equipment=True,
        )
    )

    if arg == "smoke":
        c.frames = 2
        c.image.width, c.image.height = 160, 120
        c.equipment.update(
            dict(
                monitors=(0, 1),
                instrument_tables=(0, 1),
                iv_poles=(0, 1),
                c_arm_prob=0.0,
                lamps=(0, 1),
            )
        )
        c.render.tile = 8
    elif arg not in (None, ""):
        raise ValueError(f"synthetic config: unknown variant {arg!r} (use 'smoke')")
    return c
