"""`make demo`: synthetic OR → shipped models → pipeline → paper-style tables and figures.

python -m experiments.demo [--config=configs/demo.py[:smoke]] [--workdir=outputs/demo]
"""

from absl import app, flags, logging
from ml_collections import config_flags

from mvpose_jax.pipeline_runs import run_demo

_CONFIG = config_flags.DEFINE_config_file("config", "configs/demo.py", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "output folder (default: config.output)")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    logging.set_verbosity(logging.WARNING)  # checkpoint-library chatter
    run_demo(_CONFIG.value, _WORKDIR.value)


if __name__ == "__main__":
    app.run(main)
