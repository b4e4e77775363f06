"""The command line every experiment script shares: ``--config`` and ``--workdir``."""

from __future__ import annotations

from collections.abc import Callable

from absl import app, flags, logging
from ml_collections import config_flags

from mvpose_jax import pipeline, runtime


def run_script(
    run: Callable, default_config: str, default_workdir: str | None, workdir_help: str
) -> None:
    """The command line of an experiment: ``--config`` (a config file, locked) and
    ``--workdir``; calls ``run(config, workdir)`` under ``absl.app``. A run in which every
    frame failed (:class:`mvpose_jax.pipeline.FramesFailedError`) prints its first error and
    exits with status 1."""
    config = config_flags.DEFINE_config_file("config", default_config, lock_config=True)
    workdir = flags.DEFINE_string("workdir", default_workdir, workdir_help)

    def main(argv):
        if len(argv) > 1:
            raise app.UsageError(f"unexpected arguments {argv[1:]}")
        runtime.configure()  # CPU-only: no accelerator probe; persistent compilation cache
        logging.set_verbosity(logging.WARNING)  # checkpoint-library chatter
        try:
            run(config.value, workdir.value)
        except pipeline.FramesFailedError as exc:
            # Not a bug to trace but a run without results: the first error, exit status 1.
            raise SystemExit(f"error: {exc}") from None

    app.run(main)
