"""End-to-end pipeline throughput on the CPU: frames/s, time per stage, growth with people
and views.

    python -m benchmarks.run_all --only pipeline       # writes outputs/bench/pipeline.json

Frames are rendered by the synthetic operating room at 640 x 480 with a six-camera rig and
written as an MVOR-layout dataset, so the pipeline reads them exactly as it reads MVOR.
Measured after an untimed pass over the same frames (which compiles the device programs):

* end to end: 3 views, MVOR's distribution of people, frames/s and the share of each stage;
* people: 1, 2, 3, 4, 6, 8 clinicians (3 views), seconds per frame by stage;
* views: 1 to 6 cameras (2 clinicians; the first V cameras of the rig);
* limb term: with shipped models that have it (a detector with the limb head, 3DPS limb
  weights), end to end with the term against the same models with it off (limb weights 0,
  so the detector's limb head is not computed either), runs alternated.

The prior is fitted on the end-to-end frames' own single-view skeletons (paper-size forest),
so its cost is the real one. Models: the shipped ones (``mvpose_jax/assets``); a missing
detector is replaced by an untrained tiny one and missing pictorial parameters by the
per-part argmax baseline, and the JSON says so.
Sized for ~2-4 minutes on 2 cores: 6 + 12 + 12 timed frames.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib
import shutil
import tempfile
import time

import jax
import numpy as np

from benchmarks.machine import write_json
from configs.loader import load_config
from mvpose_jax import pipeline, viz

REPO = pathlib.Path(__file__).resolve().parents[1]
PEOPLE = (1, 2, 3, 4, 6, 8)
VIEWS = (1, 2, 3, 4, 5, 6)
FRAMES_PER_SETTING = 2
E2E_FRAMES = 6
AZIMUTHS_6 = (156.0, 34.0, 103.0, 250.0, 300.0, 200.0)
STAGE_KEYS = ("inputs", "detector", "pictorial", "prior", "fuse", "refine")


def _render(out: pathlib.Path) -> dict[str, list[str]]:
    """Writes the benchmark frames; returns setting name → frame ids."""
    from mvpose_jax.data.mvor import MVORWriter
    from mvpose_jax.data.synthetic import generate as gen

    scfg = load_config(REPO / "configs" / "synthetic.py")
    scfg.camera.azimuths_deg = AZIMUTHS_6
    scfg.seed = 11
    rig = gen.dataset_rig(scfg)
    plan = [("e2e", None, i) for i in range(E2E_FRAMES)]
    plan += [(f"people_{p}", p, i) for p in PEOPLE for i in range(FRAMES_PER_SETTING)]
    ids: dict[str, list[str]] = {}
    with MVORWriter(out) as w:
        for index, (name, people, _) in enumerate(plan):
            frame, _, _ = gen.synth_frame(scfg, rig, index, 1, index, num_people=people)
            w.add(frame)
            ids.setdefault(name, []).append(frame.frame_id)
    return ids


def _models():
    """The shipped models; stand-ins (said so in the JSON) for any that are missing."""
    import ml_collections

    from mvpose_jax import detector, pictorial

    assets = REPO / "mvpose_jax" / "assets"
    models, notes = {}, []
    if (assets / "detector_rgbd").is_dir():
        notes.append("detector: shipped rgbd")
    else:
        det_cfg = ml_collections.ConfigDict(
            {
                "model": {"arch": "tiny", "width": 16, "locref": False, "head_bias_init": 0.0},
                "data": {"modality": "rgbd", "scale": 0.4},
                "seed": 0,
            }
        )
        model = detector.create_detector(det_cfg)
        model.eval()
        models["detector"] = (model, det_cfg)
        notes.append("detector: UNTRAINED tiny stand-in (assets missing)")
    if (assets / "pictorial_rgbd").is_dir():
        notes.append("pictorial: shipped rgbd")
    else:
        models["pictorial_params"] = pictorial.argmax_params()
        notes.append("pictorial: per-part argmax baseline (trained parameters missing)")
    return models, "; ".join(notes)


def _timed(pl, frames, **kw) -> tuple[float, dict, int]:
    """Wall seconds, per-stage seconds and refined skeletons of one run over ``frames``."""
    before = dict(pl.times.seconds)
    t0 = time.perf_counter()
    res = pl.run(frames, **kw)
    wall = time.perf_counter() - t0
    stages = {k: pl.times.seconds.get(k, 0.0) - before.get(k, 0.0) for k in STAGE_KEYS}
    return wall, stages, sum(len(r["skeletons"]) for r in res)


def main(out_dir: pathlib.Path) -> dict:
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="bench_pipeline_"))
    t0 = time.perf_counter()
    ids = _render(tmp)
    render_s = time.perf_counter() - t0
    print(
        f"[bench_pipeline] rendered {sum(map(len, ids.values()))} frames in {render_s:.0f} s",
        flush=True,
    )
    ds = pipeline.open_dataset(str(tmp / "annotations" / "mvor.json"))
    frames = {fid: pipeline.load_frame(ds, fid) for fid in ds.frame_ids}

    views_of = functools.partial(_views_of, frames)
    models, model_note = _models()
    cfg = load_config(REPO / "configs" / "pipeline.py")
    pl = pipeline.Pipeline(cfg, **models)

    e2e = [views_of(f, 3) for f in ids["e2e"]]
    t0 = time.perf_counter()
    pl.run(e2e, prior=False)  # untimed: compiles the detector, pictorial and refinement
    compile_s = time.perf_counter() - t0
    print(f"[bench_pipeline] warm-up (compilation) {compile_s:.0f} s", flush=True)
    recs = pl.run(e2e, prior=False, refine=False)
    prior_note = "fitted on the end-to-end frames"
    try:
        forest, counts = pipeline.fit_prior(recs, ds, cfg.prior.forest)
        pl.set_forest(forest)
    except ValueError as exc:
        prior_note = f"not run: {exc}"
    use_prior = pl.forest is not None

    print(f"[bench_pipeline] prior {prior_note}", flush=True)
    # untimed: the refinement compiles one program per row width the kept skeletons need
    pl.run(e2e, prior=use_prior)
    wall, stages, nsk = _timed(pl, e2e, prior=use_prior)
    n = len(e2e)
    total = sum(stages.values())
    end_to_end = {
        "frames": n,
        "views": 3,
        "seconds_per_frame": wall / n,
        "frames_per_s": n / wall,
        "stage_seconds_per_frame": {k: v / n for k, v in stages.items()},
        "stage_share": {k: (v / total if total else 0.0) for k, v in stages.items()},
        "skeletons_refined_per_frame": nsk / n,
    }

    limb_term = _limb_term_comparison(pl, e2e, use_prior)
    people = _people_sweep(pl, ids, views_of, use_prior)
    views = _views_sweep(pl, ids, views_of, use_prior)

    result = {
        "benchmark": "pipeline",
        "device": str(jax.devices()[0].device_kind),
        "num_devices": jax.device_count(),
        "image": "640x480",
        "models": model_note,
        "prior": prior_note,
        "render_seconds": render_s,
        "compile_seconds": compile_s,
        "end_to_end": end_to_end,
        "limb_term": limb_term,
        "people": people,
        "views": views,
        "seconds_total": time.perf_counter() - t_start,
    }
    write_json(out_dir / "pipeline.json", result, indent=1)
    _plot_sweeps(out_dir, people, views)
    shutil.rmtree(tmp, ignore_errors=True)
    print(format_table(result))
    return result


def _limb_term_comparison(pl, frames, use_prior, repeats: int = 3) -> dict | None:
    """Frames/s end to end with the limb term and with it off (the same models, limb weights
    0), alternated ``repeats`` times; None when the models lack the term."""
    if not pl.uses_limb_fields:
        return None
    params = pl.pictorial_params
    off = pipeline.Pipeline(
        pl.config,
        detector=(pl.detector_model(), pl.detector_config),
        pictorial_params=dataclasses.replace(params, limb=np.zeros_like(params.limb)),
        forest=pl.forest,
        part_lengths=pl.part_lengths if pl.use_refine else None,
        mesh=pl.mesh,
    )
    off.run(frames, prior=False)  # untimed: compiles the programs without the term
    on_s, off_s = [], []
    for _ in range(repeats):
        on_s.append(_timed(pl, frames, prior=use_prior)[0])
        off_s.append(_timed(off, frames, prior=use_prior)[0])
    n = len(frames)
    on_fps, off_fps = n / float(np.median(on_s)), n / float(np.median(off_s))
    print(
        f"[bench_pipeline] limb term on {on_fps:.2f} frames/s, off {off_fps:.2f} frames/s",
        flush=True,
    )
    return {
        "frames": n,
        "repeats": repeats,
        "frames_per_s_on": on_fps,
        "frames_per_s_off": off_fps,
        "on_over_off_time": (1.0 / on_fps) / (1.0 / off_fps),
        "seconds_on": on_s,
        "seconds_off": off_s,
    }


def _views_of(frames, fid, nv):
    """The first ``nv`` views of a loaded frame as a :class:`pipeline.FrameInput`."""
    f = frames[fid]
    keep = list(range(nv))
    return pipeline.FrameInput(
        frame_id=f.frame_id,
        image_ids=f.image_ids[:nv],
        views=tuple(keep),
        num_views=nv,
        rig=pipeline.sub_rig(f.rig, keep),
        color=f.color[:nv],
        depth=f.depth[:nv],
    )


def _people_sweep(pl, ids, views_of, use_prior) -> dict:
    """Time per frame (and per stage) against the number of clinicians, 3 views."""
    people = {
        "x": list(PEOPLE),
        "seconds_per_frame": [],
        "stage_seconds_per_frame": [],
        "skeletons_refined_per_frame": [],
    }
    for p in PEOPLE:
        fr = [views_of(f, 3) for f in ids[f"people_{p}"]]
        pl.run(fr, prior=use_prior)  # untimed: a new row width of the refinement compiles
        wall, stages, nsk = _timed(pl, fr, prior=use_prior)
        people["seconds_per_frame"].append(wall / len(fr))
        people["stage_seconds_per_frame"].append({k: v / len(fr) for k, v in stages.items()})
        people["skeletons_refined_per_frame"].append(nsk / len(fr))
        print(f"[bench_pipeline] {p} people: {wall / len(fr):.2f} s/frame", flush=True)
    return people


def _views_sweep(pl, ids, views_of, use_prior) -> dict:
    """Time per frame (and per stage) against the number of views, 2 clinicians."""
    views = {
        "x": list(VIEWS),
        "seconds_per_frame": [],
        "stage_seconds_per_frame": [],
        "skeletons_refined_per_frame": [],
        "compile_seconds": [],
    }
    for nv in VIEWS:
        fr = [views_of(f, nv) for f in ids["people_2"]]
        t0 = time.perf_counter()
        # Untimed pass over the same frames: the refinement compiles once per view count (a
        # frame without fused skeletons would not trigger it).
        pl.run(fr, prior=use_prior)
        views["compile_seconds"].append(time.perf_counter() - t0)
        wall, stages, nsk = _timed(pl, fr, prior=use_prior)
        views["seconds_per_frame"].append(wall / len(fr))
        views["stage_seconds_per_frame"].append({k: v / len(fr) for k, v in stages.items()})
        views["skeletons_refined_per_frame"].append(nsk / len(fr))
        print(f"[bench_pipeline] {nv} views: {wall / len(fr):.2f} s/frame", flush=True)
    return views


def _plot_sweeps(out_dir, people: dict, views: dict) -> None:
    """``pipeline_people.png`` and ``pipeline_views.png``: total and stage time per frame."""
    for name, xs, sweep, xlabel in (
        ("people", PEOPLE, people, "clinicians in the frame (3 views)"),
        ("views", VIEWS, views, "views (2 clinicians)"),
    ):
        fig = viz.plot_curves(
            xs,
            {
                "total": sweep["seconds_per_frame"],
                **{
                    k: [s[k] for s in sweep["stage_seconds_per_frame"]]
                    for k in ("detector", "pictorial", "refine", "prior")
                },
            },
            xlabel=xlabel,
            ylabel="seconds per frame",
            title=f"pipeline time vs {name}",
        )
        viz.save_figure(fig, out_dir / f"pipeline_{name}.png")


def format_table(r: dict) -> str:
    e = r["end_to_end"]
    lines = [
        f"pipeline, {r['image']}, {r['num_devices']} x {r['device']}; models: {r['models']}",
        f"end to end (3 views): {e['frames_per_s']:.2f} frames/s "
        f"({e['seconds_per_frame']:.2f} s/frame, {e['skeletons_refined_per_frame']:.1f} "
        f"skeletons refined per frame); compile {r['compile_seconds']:.0f} s",
        "share of time: " + ", ".join(f"{k} {100 * v:.0f}%" for k, v in e["stage_share"].items()),
    ]
    lt = r.get("limb_term")
    if lt:
        lines.append(
            f"limb term: on {lt['frames_per_s_on']:.2f} frames/s, off {lt['frames_per_s_off']:.2f} "
            f"frames/s (time on / off {lt['on_over_off_time']:.2f}, median of {lt['repeats']})"
        )
    for name, unit in (("people", "people"), ("views", "views")):
        d = r[name]
        base = d["seconds_per_frame"][0]
        lines.append(
            f"{unit:>7} {'s/frame':>8} {'ratio':>6} {'detector':>9} {'pictorial':>9} "
            f"{'refine':>7} {'skel.':>6}"
        )
        for x, t, st, nsk in zip(
            d["x"],
            d["seconds_per_frame"],
            d["stage_seconds_per_frame"],
            d["skeletons_refined_per_frame"],
        ):
            lines.append(
                f"{x:>7} {t:>8.3f} {t / base:>6.2f} {st['detector']:>9.3f} "
                f"{st['pictorial']:>9.3f} {st['refine']:>7.3f} {nsk:>6.1f}"
            )
    return "\n".join(lines)


if __name__ == "__main__":
    main(pathlib.Path("outputs/bench"))
