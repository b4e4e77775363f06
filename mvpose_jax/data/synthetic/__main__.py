"""``python -m mvpose_jax.data.synthetic generate|render-mvor``: synthetic MVOR-layout datasets."""

from __future__ import annotations

from pathlib import Path

from absl import app, flags
from ml_collections import config_flags

from mvpose_jax.data.synthetic import config as config_lib
from mvpose_jax.data.synthetic.generate import generate_dataset
from mvpose_jax.data.synthetic.mvor_render import render_mvor

# The library's own settings file, so that the command runs without --config wherever the
# package is installed.
_DEFAULT_CONFIG = str(Path(config_lib.__file__).resolve())

_CONFIG = config_flags.DEFINE_config_file(
    "config",
    _DEFAULT_CONFIG,
    "synthetic config file[:variant] (default: the library's mvpose_jax/data/synthetic/config.py)",
    lock_config=True,
)
_OUT = flags.DEFINE_string("out", None, "output dataset root")
_FRAMES = flags.DEFINE_integer(
    "frames",
    None,
    "number of frames (generate: default the config's; render-mvor: default all annotated frames)",
)
_SEED = flags.DEFINE_integer("seed", None, "random seed (default the config's)")
_DAYS = flags.DEFINE_integer("days", None, "recording days to split the frames over")
_ANN = flags.DEFINE_string("annotations", None, "render-mvor: input MVOR annotation JSON")
_PREVIEW = flags.DEFINE_string("preview", None, "write a contact sheet PNG of the first frames")
_PREVIEW_WIDTH = flags.DEFINE_integer(
    "preview_width", 320, "width of each image in the contact sheet, pixels"
)
_PREVIEW_FRAMES = flags.DEFINE_integer("preview_frames", 3, "frames (rows) in the contact sheet")
_QUIET = flags.DEFINE_bool("quiet", False, "no progress bar")

_COMMANDS = ("generate", "render-mvor")


def main(argv):
    if len(argv) != 2 or argv[1] not in _COMMANDS:
        raise app.UsageError(
            f"usage: python -m mvpose_jax.data.synthetic {{{','.join(_COMMANDS)}}} --out DIR [...]"
        )
    if not _OUT.value:
        raise app.UsageError("--out is required")
    cfg = _CONFIG.value
    with cfg.unlocked():
        if _SEED.value is not None:
            cfg.seed = _SEED.value
        if argv[1] == "generate":
            if _FRAMES.value is not None:
                cfg.frames = _FRAMES.value
            if _DAYS.value is not None:
                cfg.days = _DAYS.value
    if argv[1] == "generate":
        path = generate_dataset(
            _OUT.value,
            cfg,
            preview=_PREVIEW.value,
            preview_width=_PREVIEW_WIDTH.value,
            preview_frames=_PREVIEW_FRAMES.value,
            progress=not _QUIET.value,
        )
    else:
        if not _ANN.value:
            raise app.UsageError("render-mvor needs --annotations ANN.json")
        path = render_mvor(
            _ANN.value,
            _OUT.value,
            cfg,
            frames=_FRAMES.value,
            preview=_PREVIEW.value,
            preview_width=_PREVIEW_WIDTH.value,
            preview_frames=_PREVIEW_FRAMES.value,
            progress=not _QUIET.value,
        )
    print(f"wrote {path}")


if __name__ == "__main__":
    app.run(main)
