"""4-fold leave-one-day-out cross-validation of the whole pipeline (the paper's protocol).

    python -m experiments.crossval --config=configs/pipeline.py \
        [--config.data.annotations=DIR/annotations/mvor.json] [--workdir=outputs/crossval]

Without ``data.annotations`` a 4-day synthetic operating room (``config.synthetic``) is
generated once and reused.
"""

from absl import app, flags, logging
from ml_collections import config_flags

from mvpose_jax.pipeline_runs import run_crossval

_CONFIG = config_flags.DEFINE_config_file("config", "configs/pipeline.py", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", "outputs/crossval", "output folder")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    logging.set_verbosity(logging.WARNING)  # checkpoint-library chatter
    run_crossval(_CONFIG.value, _WORKDIR.value)


if __name__ == "__main__":
    app.run(main)
