"""Figure 4(b): 3D clinician detection PR after cross-view fusion, with/without the prior.

    python -m experiments.detection3d --config=configs/detection3d.py[:smoke] \
        [--workdir=outputs/detection3d]
"""

from absl import app, flags, logging
from ml_collections import config_flags

from mvpose_jax import runtime
from mvpose_jax.prior.experiment import run_detection3d

_CONFIG = config_flags.DEFINE_config_file("config", "configs/detection3d.py", lock_config=True)
_WORKDIR = flags.DEFINE_string(
    "workdir", "outputs/detection3d", "where metrics.json and figures go"
)


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    runtime.configure()  # CPU-only: no accelerator probe; persistent compilation cache
    logging.set_verbosity(logging.WARNING)  # checkpoint-library chatter
    run_detection3d(_CONFIG.value, _WORKDIR.value)


if __name__ == "__main__":
    app.run(main)
