"""Renders the corpus over many rigs and rooms: training shards and held-out MVOR-layout splits.

    python -m experiments.render_corpus --config=configs/corpus.py --workdir=outputs/corpus

Resumable: run the same command again to complete an interrupted corpus. Writes
``<workdir>/corpus.json`` (the manifest), ``<workdir>/train/rig_NNNN.npz`` and
``<workdir>/{fit,val,test}/`` (MVOR layout, one recording day per rig).
"""

from absl import app, flags
from ml_collections import config_flags

from mvpose_jax import runtime
from mvpose_jax.data import shards
from mvpose_jax.data.synthetic.corpus import render_corpus

_CONFIG = config_flags.DEFINE_config_file("config", "configs/corpus.py", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", "outputs/corpus", "corpus root")
_QUIET = flags.DEFINE_bool("quiet", False, "no progress bars")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    runtime.configure()  # CPU-only: no accelerator probe; persistent compilation cache
    path = render_corpus(_WORKDIR.value, _CONFIG.value, progress=not _QUIET.value)
    m = shards.read_manifest(path)
    views = sum(s["views"] for s in m["shards"])
    mb = sum(s["bytes"] for s in m["shards"]) / 1e6
    print(f"corpus {path}: {len(m['shards'])} training rigs, {views} views ({mb:.0f} MB)")
    for d in m["datasets"]:
        print(f"  {d['split']}: {d['rigs']} rigs, {d['frames']} frames -> {d['annotations']}")


if __name__ == "__main__":
    app.run(main)
