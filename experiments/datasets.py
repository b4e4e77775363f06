"""The experiments' datasets: MVOR-layout annotations or the generated synthetic room, and
the 3D truth they are scored against."""

from __future__ import annotations

import json
import pathlib

from configs.synthetic import get_config as synthetic_config
from mvpose_jax.data.mvor import load_mvor
from mvpose_jax.data.surface import surface_annotations
from mvpose_jax.data.synthetic import generate_dataset


def load_dataset(data_cfg, *, images: bool = True):
    """The configured MVOR-layout dataset, generating the synthetic one when needed.

    Args:
      data_cfg: ``annotations`` ("" = the synthetic dataset of ``synthetic``), ``root``
        ("" = two levels above the annotation file, MVOR's layout), ``days``.
      images: whether the caller reads images; True checks the image root now (a root
        without the images' ``dayN/camM/{color,depth}`` folders is refused, naming the
        folder looked for), False opens the annotations without checking it (for
        experiments that read the ground truth only).
    """
    if data_cfg.annotations:
        ann = pathlib.Path(data_cfg.annotations)
        root = pathlib.Path(data_cfg.root) if data_cfg.root else ann.parent.parent
        ds = load_mvor(ann, root=root, check_root=False)
        if images:
            try:
                ds.check_root()
            except ValueError as exc:
                if data_cfg.root:
                    raise
                raise ValueError(
                    f"{exc} (data.root is not set, so the image root was taken as {root}, "
                    "two levels above the annotation file; set data.root)"
                ) from None
    else:
        syn = data_cfg.synthetic
        out = pathlib.Path(syn.out)
        ann = out / "annotations" / "mvor.json"
        if not ann.is_file():
            scfg = synthetic_config(syn.variant or None)
            for key, value in (
                ("frames", syn.frames),
                ("num_frames", syn.frames),
                ("days", syn.days),
                ("num_days", syn.days),
                ("seed", syn.seed),
            ):
                if key in scfg:
                    scfg[key] = value
            ann = pathlib.Path(generate_dataset(out, scfg))
        ds = load_mvor(ann, root=ann.parent.parent, check_root=images)
    if data_cfg.days:
        ds = ds.split(list(data_cfg.days))
    return ds


def synthetic_dataset(syn_cfg, *, progress: bool = True) -> pathlib.Path:
    """Generates (once) the synthetic dataset of ``syn_cfg``; returns its annotation file.

    An existing dataset in ``syn_cfg.out`` with the same number of frames, days and seed is
    reused.
    """
    out = pathlib.Path(syn_cfg.out)
    ann = out / "annotations" / "mvor.json"
    if ann.is_file():
        info = json.loads(ann.read_text()).get("info", {})
        if (info.get("frames"), info.get("days"), info.get("seed")) == (
            int(syn_cfg.frames),
            int(syn_cfg.days),
            int(syn_cfg.seed),
        ):
            return ann
    scfg = synthetic_config(syn_cfg.variant or None)
    scfg.frames = int(syn_cfg.frames)
    scfg.days = int(syn_cfg.days)
    scfg.seed = int(syn_cfg.seed)
    return pathlib.Path(generate_dataset(out, scfg, progress=progress))


TRUTHS = ("centres", "surface")


def with_truth(dataset, data_config, progress=print):
    """``dataset`` with the 3D truth ``data_config.truth`` names ("centres": as stored;
    "surface": re-annotated on the depth surface, :mod:`mvpose_jax.data.surface`)."""
    truth = data_config.get("truth", "centres")
    if truth not in TRUTHS:
        raise ValueError(f"multiview experiment: data.truth must be one of {TRUTHS}, got {truth!r}")
    if truth == "centres":
        return dataset
    return surface_annotations(dataset, progress=progress)
