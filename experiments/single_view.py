"""Table 1: single-view pose estimation (Deep3DPS settings, 2D PS, detector argmax), PCK.

    python -m experiments.single_view --config=configs/single_view.py[:smoke] \
        [--workdir=outputs/single_view]
"""

from absl import app, flags, logging
from ml_collections import config_flags

from mvpose_jax.pictorial.experiment import run_table1

_CONFIG = config_flags.DEFINE_config_file("config", "configs/single_view.py", lock_config=True)
_WORKDIR = flags.DEFINE_string(
    "workdir", "outputs/single_view", "where metrics.json, table.txt and detections.png go"
)


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    logging.set_verbosity(logging.WARNING)  # checkpoint-library chatter
    run_table1(_CONFIG.value, _WORKDIR.value)


if __name__ == "__main__":
    app.run(main)
