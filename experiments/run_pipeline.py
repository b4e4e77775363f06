"""The whole pipeline on any MVOR-layout dataset: predictions, metrics.json, figures.

    python -m experiments.run_pipeline --config=configs/pipeline.py \
        --config.data.annotations=DIR/annotations/mvor.json [--config.data.root=DIR] \
        [--config.data.train_days=1] [--config.output=outputs/pipeline]

Interrupted runs continue where they stopped (``results.jsonl`` in the output folder).
"""

from absl import app, flags, logging
from ml_collections import config_flags

from mvpose_jax.pipeline_runs import run_experiment

_CONFIG = config_flags.DEFINE_config_file("config", "configs/pipeline.py", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "output folder (default: config.output)")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    logging.set_verbosity(logging.WARNING)  # checkpoint-library chatter
    run_experiment(_CONFIG.value, _WORKDIR.value)


if __name__ == "__main__":
    app.run(main)
