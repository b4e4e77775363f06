"""Results of pipeline runs: the durable, resumable runner, result files and their scores."""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import jax
from tqdm.auto import tqdm

from mvpose_jax import distributed, evaluate
from mvpose_jax.files import write_json_atomic
from mvpose_jax.pipeline.core import STAGES, Pipeline
from mvpose_jax.pipeline.frames import load_frame

__all__ = [
    "RESULTS_NAME",
    "ResultsWriter",
    "RunSummary",
    "collect_results",
    "evaluate_records",
    "export_predictions",
    "format_report",
    "read_results",
    "results_path",
    "run_batch",
    "run_dataset",
]

RESULTS_NAME = "results.jsonl"


def read_results(path) -> tuple[list[dict], int]:
    """Reads a results JSONL file, tolerating a torn last line.

    Returns:
      (the records of complete lines, the byte length of the complete prefix). A line that
      is not complete JSON (a run killed while writing it) ends the readable part.
    """
    path = pathlib.Path(path)
    if not path.exists():
        return [], 0
    data = path.read_bytes()
    records, good = [], 0
    pos = 0
    while pos < len(data):
        nl = data.find(b"\n", pos)
        if nl < 0:
            break
        line = data[pos:nl]
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            break
        if not isinstance(rec, dict) or "frame_id" not in rec:
            break
        records.append(rec)
        pos = nl + 1
        good = pos
    return records, good


class ResultsWriter:
    """Appends one JSON line per finished frame, durably (flush + fsync per line).

    Opening an existing file keeps its complete lines and cuts a torn last line, so a run
    killed at any point resumes from exactly the frames it had finished.
    """

    def __init__(self, path):
        self.path = pathlib.Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        records, good = read_results(self.path)
        self.done = {r["frame_id"] for r in records}
        if self.path.exists() and self.path.stat().st_size != good:
            with open(self.path, "r+b") as f:
                f.truncate(good)
                f.flush()
                os.fsync(f.fileno())
        self._f = open(self.path, "ab")

    def write(self, record: dict) -> None:
        line = json.dumps(record, separators=(",", ":")).encode() + b"\n"
        self._f.write(line)
        self._f.flush()
        os.fsync(self._f.fileno())
        self.done.add(record["frame_id"])

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@dataclasses.dataclass
class RunSummary:
    """What a batch run did."""

    results_path: str
    frames_total: int
    frames_done_before: int
    frames_run: int
    seconds: float
    errors: list = dataclasses.field(default_factory=list)


def run_batch(
    process: Callable[[list[Any]], list[dict]],
    frame_ids: Sequence[str],
    load: Callable[[str], Any],
    results_path,
    *,
    batch_size: int = 1,
    progress: bool = True,
    desc: str = "frames",
    max_frames: int | None = None,
    on_error: str = "raise",
) -> RunSummary:
    """Runs ``process`` over frames in batches, one durable JSON line per finished frame.

    Frames already in ``results_path`` are skipped (resume by frame id); the rest are loaded
    with ``load(frame_id)``, processed ``batch_size`` at a time, and written in input order
    as soon as their batch finishes.

    Args:
      process: list of loaded frames → list of result dicts (each with ``frame_id``).
      frame_ids: the frames to have results for, in order.
      load: frame id → frame.
      results_path: the JSONL file (created or continued).
      batch_size: frames per call of ``process``.
      max_frames: stop after this many newly processed frames (None = all).
      on_error: "raise" stops at the first failing frame (finished frames stay written);
        "record" writes ``{"frame_id", "error"}`` for a frame that fails to load and goes on.

    Returns:
      A :class:`RunSummary`.
    """
    if on_error not in ("raise", "record"):
        raise ValueError(f"run_batch: on_error must be 'raise' or 'record', got {on_error!r}")
    if batch_size < 1:
        raise ValueError(f"run_batch: batch_size must be >= 1, got {batch_size}")
    frame_ids = [str(f) for f in frame_ids]
    if len(set(frame_ids)) != len(frame_ids):
        raise ValueError("run_batch: frame ids are not unique")
    t0 = time.perf_counter()
    errors = []
    with ResultsWriter(results_path) as writer:
        before = len(writer.done & set(frame_ids))
        todo = [f for f in frame_ids if f not in writer.done]
        if max_frames is not None:
            todo = todo[: max(0, int(max_frames))]
        bar = None
        if progress:
            bar = tqdm(
                total=len(frame_ids), initial=before, desc=desc, unit="frame", dynamic_ncols=True
            )
        run = 0
        try:
            for start in range(0, len(todo), batch_size):
                ids = todo[start : start + batch_size]
                frames, ok_ids = _load_frames(ids, load, writer, errors, on_error)
                out = process(frames) if frames else []
                _write_results(writer, ok_ids, out)
                run += len(ids)
                if bar is not None:
                    bar.update(len(ids))
        finally:
            if bar is not None:
                bar.close()
    return RunSummary(
        str(results_path), len(frame_ids), before, run, time.perf_counter() - t0, errors
    )


def _load_frames(ids, load, writer: ResultsWriter, errors: list, on_error: str):
    """(loaded frames, their ids); a frame that fails to load is raised or recorded."""
    frames, ok_ids = [], []
    for fid in ids:
        try:
            frames.append(load(fid))
            ok_ids.append(fid)
        except Exception as exc:
            if on_error == "raise":
                raise
            err = f"{type(exc).__name__}: {exc}"
            errors.append((fid, err))
            writer.write({"frame_id": fid, "error": err})
    return frames, ok_ids


def _write_results(writer: ResultsWriter, ids: list[str], out: list[dict]) -> None:
    """Writes one batch's results in input order, checking they are the frames asked for."""
    if len(out) != len(ids):
        raise RuntimeError(f"run_batch: process returned {len(out)} results for {len(ids)} frames")
    for fid, rec in zip(ids, out):
        if str(rec.get("frame_id")) != fid:
            raise RuntimeError(
                f"run_batch: result for {rec.get('frame_id')!r} where {fid!r} was expected"
            )
        writer.write(rec)


def export_predictions(records: Iterable[dict], out_dir) -> dict[str, str]:
    """Writes the files the evaluation CLI and other tools read.

    Files (in ``out_dir``):
      predictions3d.json: the final 3D skeletons, the ``errors3d`` / ``detect3d`` format —
        a list of {"image_ids": multi-view id, "keypoints3D": 10 × (X, Y, Z) flat, mm,
        camera-1 frame, "score", "support"} (plus "valid").
      predictions3d_initial.json: the same for the fused skeletons before refinement.
      detections2d.json: every single-view skeleton as a COCO-style keypoint result
        {"image_id", "score", "keypoints": 10 × (u, v, s) flat} — the ``pck2d`` format.
      skeletons_room.json: per frame, the final skeletons in the room frame with support
        and views.

    Returns:
      name → path of every file written.
    """
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    final, initial, dets, room = [], [], [], []
    for rec in sorted(records, key=lambda r: r["frame_id"]):
        if "error" in rec:
            continue
        fid = rec["frame_id"]
        frame_room = []
        for s in rec["skeletons"]:
            base = {
                "image_ids": fid,
                "score": s["score"],
                "support": s["support"],
                "valid": s["valid"],
            }
            final.append({**base, "keypoints3D": s["keypoints3D"]})
            initial.append({**base, "keypoints3D": s["initial3D"]})
            frame_room.append(
                {
                    "keypoints3D": s["keypoints3D_room"],
                    "valid": s["valid"],
                    "score": s["score"],
                    "support": s["support"],
                    "views": s["views"],
                }
            )
        room.append(
            {
                "frame_id": fid,
                "image_ids": rec["image_ids"],
                "missing_views": rec.get("missing_views", []),
                "skeletons": frame_room,
            }
        )
        for d in rec["detections2d"]:
            dets.append(
                {
                    "image_id": d["image_id"],
                    "category_id": 1,
                    "score": d["score"],
                    "keypoints": d["keypoints"],
                    "prior": d.get("prior"),
                    "kept": d.get("kept", True),
                }
            )
    paths = {}
    for name, obj in (
        ("predictions3d", final),
        ("predictions3d_initial", initial),
        ("detections2d", dets),
        ("skeletons_room", room),
    ):
        paths[name] = str(write_json_atomic(out_dir / f"{name}.json", obj))
    return paths


def results_path(
    out_dir, process_index: int | None = None, process_count: int | None = None
) -> pathlib.Path:
    """``out_dir/results.jsonl``, or ``results.p<i>.jsonl`` when several processes run."""
    pc = jax.process_count() if process_count is None else process_count
    pi = jax.process_index() if process_index is None else process_index
    name = RESULTS_NAME if pc == 1 else f"results.p{pi}.jsonl"
    return pathlib.Path(out_dir) / name


def collect_results(out_dir) -> list[dict]:
    """All complete records of every results file in ``out_dir``, sorted by frame id.

    A frame written by several files (a run repeated with another process count) is taken
    once, from the first file in name order.
    """
    seen, out = set(), []
    for p in sorted(pathlib.Path(out_dir).glob("results*.jsonl")):
        for rec in read_results(p)[0]:
            if rec["frame_id"] not in seen:
                seen.add(rec["frame_id"])
                out.append(rec)
    return sorted(out, key=lambda r: r["frame_id"])


def run_dataset(
    pipeline: Pipeline,
    dataset,
    out_dir,
    *,
    frame_ids: Sequence[str] | None = None,
    resume: bool = True,
    progress: bool = True,
    batch_frames: int | None = None,
    max_frames: int | None = None,
    on_error: str = "record",
    **run_kwargs,
) -> RunSummary:
    """Runs the pipeline over a dataset's frames, durably and resumably.

    Each process (``jax.process_count()`` > 1 under ``jax.distributed``) takes every
    P-th frame and writes its own results file; see :func:`results_path`.

    Args:
      pipeline: the :class:`Pipeline`.
      dataset: an ``MVORDataset`` with an image root.
      out_dir: where ``results*.jsonl`` go.
      frame_ids: the frames (default: all of the dataset's).
      resume: keep and skip frames already in the results file; False starts afresh.
      batch_frames: frames per device call (default ``config.runner.batch_frames``).
      max_frames: stop after this many newly processed frames.
      on_error: "record" writes an error line for a frame that cannot be loaded (every view
        missing, unreadable PNG) and goes on; "raise" stops.
      run_kwargs: passed to :meth:`Pipeline.run` (``prior=False``, ``refine=False``).

    Returns:
      The :class:`RunSummary` of this process.
    """
    ids = list(dataset.frame_ids if frame_ids is None else frame_ids)
    if not ids:
        raise ValueError("run_dataset: no frames to run (an empty recording)")
    ids = distributed.process_shard(ids)
    path = results_path(out_dir)
    if not resume and path.exists():
        path.unlink()
    # Results of other models or settings are never mixed into a resumed run: a results file
    # written under another fingerprint is moved aside and the run starts afresh.
    fp = pipeline.fingerprint(**run_kwargs)
    info_path = path.with_name(path.stem + ".info.json")
    if path.exists():
        old = json.loads(info_path.read_text()).get("fingerprint") if info_path.exists() else None
        if old != fp:
            stale = path.with_name(f"{path.stem}.stale-{(old or 'unknown')[:8]}.jsonl.old")
            os.replace(path, stale)
            print(
                f"[pipeline] {path} was written by other models or settings; moved to "
                f"{stale.name}, starting afresh"
            )
    path.parent.mkdir(parents=True, exist_ok=True)
    info_path.write_text(json.dumps({"fingerprint": fp, "run": run_kwargs}))
    bs = int(batch_frames or pipeline.config.runner.batch_frames)
    process = (lambda frames: pipeline.run(frames, **run_kwargs)) if run_kwargs else pipeline.run
    return run_batch(
        process,
        ids,
        lambda fid: load_frame(dataset, fid),
        path,
        batch_size=bs,
        progress=progress,
        max_frames=max_frames,
        on_error=on_error,
        desc="pipeline",
    )


def evaluate_records(dataset, records: Sequence[dict], out_dir) -> dict:
    """The paper's metrics of pipeline results on the frames of ``dataset``.

    Writes the predictions files into ``out_dir`` and scores them with
    :mod:`mvpose_jax.evaluate` exactly as its CLI would.

    Returns:
      {"pck2d", "errors3d_initial", "errors3d", "detect3d", "detect3d_initial",
       "num_frames", "num_failed_frames", "stages", "files"}.
    """
    records = [r for r in records if r["frame_id"] in set(dataset.frame_ids)]
    failed = [r["frame_id"] for r in records if "error" in r]
    paths = export_predictions(records, out_dir)
    ok = [r for r in records if "error" not in r]
    stages = sorted({s for r in ok for s in r["stages"]}, key=STAGES.index)
    return {
        "pck2d": evaluate.pck2d(dataset, paths["detections2d"]),
        "errors3d_initial": evaluate.errors3d(dataset, paths["predictions3d_initial"]),
        "errors3d": evaluate.errors3d(dataset, paths["predictions3d"]),
        "detect3d": evaluate.detect3d(dataset, paths["predictions3d"]),
        "detect3d_initial": evaluate.detect3d(dataset, paths["predictions3d_initial"]),
        "num_frames": len(ok),
        "num_failed_frames": len(failed),
        "failed_frames": failed,
        "stages": stages,
        "files": paths,
    }


def format_report(metrics: dict, title: str = "") -> str:
    """The paper-style tables of :func:`evaluate_records`'s metrics."""
    refined = "refine" in metrics["stages"]
    lines = []
    if title:
        lines += [title, "=" * len(title)]
    lines.append(
        f"stages run: {' -> '.join(metrics['stages'])}   frames: {metrics['num_frames']}"
        + (f" ({metrics['num_failed_frames']} failed)" if metrics["num_failed_frames"] else "")
    )
    lines += [
        "",
        "Single-view PCK@0.2 (MVOR protocol), every single-view skeleton (Table 1)",
        evaluate.format_pck(metrics["pck2d"]),
        "",
    ]
    lines += [
        "Initial 3D skeletons (after fusion)",
        evaluate.format_errors3d(metrics["errors3d_initial"]),
        "",
    ]
    if refined:
        lines += ["After multi-view refinement", evaluate.format_errors3d(metrics["errors3d"]), ""]
    else:
        lines += ["(refinement did not run: no 'after' table)", ""]
    lines += [
        "3D detection after fusion" + (" and refinement" if refined else ""),
        evaluate.format_detect3d(metrics["detect3d"]),
    ]
    return "\n".join(lines)
