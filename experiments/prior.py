"""Figure 4(a): accuracy of the OR prior against auto-context layers, with/without flipping.

python -m experiments.prior --config=configs/prior.py[:smoke] [--workdir=outputs/prior]
"""

from absl import app, flags, logging
from ml_collections import config_flags

from mvpose_jax import runtime
from mvpose_jax.prior.experiment import run_prior

_CONFIG = config_flags.DEFINE_config_file("config", "configs/prior.py", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", "outputs/prior", "where metrics.json and figures go")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    runtime.configure()  # CPU-only: no accelerator probe; persistent compilation cache
    logging.set_verbosity(logging.WARNING)  # checkpoint-library chatter
    run_prior(_CONFIG.value, _WORKDIR.value)


if __name__ == "__main__":
    app.run(main)
