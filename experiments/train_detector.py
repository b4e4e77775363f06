"""Trains the RGB-D (or RGB / depth) part detector on an MVOR-layout dataset.

    python -m experiments.train_detector --config=configs/detector.py:shipped \
        --config.data.annotations=outputs/det_synth/annotations/mvor.json \
        --config.data.root=outputs/det_synth --workdir=outputs/train_detector

Resumes from ``<workdir>/checkpoints`` when present; writes ``metrics.jsonl``,
``metrics.json``, ``checkpoints/`` and the weights-only ``export/`` under the workdir and
prints the validation per-part peak PCK table.
"""

from absl import app, flags
from ml_collections import config_flags

from mvpose_jax import runtime
from mvpose_jax.detector.train import format_pck_table, train_and_evaluate

_CONFIG = config_flags.DEFINE_config_file(
    "config", "configs/detector.py", "detector config", lock_config=True
)
_WORKDIR = flags.DEFINE_string("workdir", "outputs/train_detector", "output directory")
_STOP = flags.DEFINE_integer("stop_at_step", None, "stop early (keeps the schedule)")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    runtime.configure()  # CPU-only: no accelerator probe; persistent compilation cache
    cfg = _CONFIG.value
    out = train_and_evaluate(cfg, _WORKDIR.value, stop_at_step=_STOP.value)
    if out["val_pck"]:
        print(
            f"validation per-part peak PCK (MVOR threshold 0.2), {out['num_val_images']} "
            f"images, step {out['step']}"
        )
        print(format_pck_table({cfg.data.modality: out["val_pck"]}))


if __name__ == "__main__":
    app.run(main)
