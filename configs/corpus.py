"""Config of the rendered corpus over many rigs and rooms (``mvpose_jax.data.synthetic.corpus``).

    python -m experiments.render_corpus --config=configs/corpus.py --workdir=outputs/corpus

``:smoke`` renders a tiny corpus (160 x 120, a few frames per split) for tests. The
synthetic scene settings are those of ``configs/synthetic.py`` (people, equipment, sensor);
this file adds the ``corpus`` block: rigs and frames per split, the camera-rig distribution
and the per-rig room distribution.
"""

import ml_collections

from configs import synthetic


def get_config(arg=None):
    args = set(arg.split(",")) if arg else set()
    c = synthetic.get_config("smoke" if "smoke" in args else None)
    c.seed = 2026
    # 1-6 clinicians, more crowded than MVOR's frames (half of which hold one person), so
    # every split sees people close together and occluding each other.
    c.people.count_probs = (0.2, 0.2, 0.2, 0.15, 0.15, 0.1)

    co = ml_collections.ConfigDict()
    co.rigs = ml_collections.ConfigDict(dict(train=120, fit=6, val=6, test=9))
    co.frames = ml_collections.ConfigDict(dict(train=25, fit=25, val=20, test=24))
    co.views = ml_collections.ConfigDict(dict(train=(2, 4), eval=3))
    co.shard_scale = 0.5  # training views are stored at half size (320 x 240 for 640 x 480)
    co.max_persons = 8
    co.camera = ml_collections.ConfigDict(
        dict(
            height=(2200.0, 3000.0),  # above the floor, mm
            distance=(1800.0, 4000.0),  # horizontal, from the aimed point, mm
            min_separation_deg=40.0,
            target_xy_std=(500.0, 350.0),  # aimed point around the table centre, mm
            target_z=(-700.0, -100.0),  # room frame (floor -1000, table top -80), mm
            roll_std_deg=3.0,
            focal=(480.0, 620.0),  # px at 640 wide (Kinect-like to narrower lenses)
            principal_std=6.0,
            floor_z=0.0,  # set from room.floor_z
        )
    )
    co.room = ml_collections.ConfigDict(
        dict(
            height=(2800.0, 3400.0),
            size_x=(5500.0, 9500.0),
            size_y=(5000.0, 9000.0),
            ambient=(0.08, 0.26),
            intensity=(0.08, 0.28),
            num_lights=(2, 4),
        )
    )
    c.corpus = co

    if "smoke" in args:
        co.rigs.update(dict(train=2, fit=1, val=1, test=1))
        co.frames.update(dict(train=2, fit=2, val=2, test=2))
        c.people.count_probs = (0.5, 0.5)
    unknown = args - {"smoke"}
    if unknown:
        raise ValueError(f"configs/corpus.py: unknown variants {sorted(unknown)}")
    return c
