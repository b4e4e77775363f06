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
    "ERRORS_NAME",
    "RESULTS_NAME",
    "FramesFailedError",
    "ResultsWriter",
    "RunSummary",
    "collect_results",
    "evaluate_records",
    "export_predictions",
    "latest_records",
    "read_results",
    "results_path",
    "run_batch",
    "run_dataset",
    "truth_present",
]

RESULTS_NAME = "results.jsonl"
#: the failed frames of a run and their errors, written by :func:`evaluate_records`.
ERRORS_NAME = "errors.json"


class FramesFailedError(RuntimeError):
    """Every frame of a run failed: there is no result to evaluate.

    Attributes:
      summary: the :class:`RunSummary` of the run (None when raised on results read back).
    """

    def __init__(self, message: str, summary: RunSummary | None = None):
        super().__init__(message)
        self.summary = summary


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
    killed at any point resumes from exactly the frames it had finished. A frame whose
    latest line is an error (``{"frame_id", "error"}``) is not finished: a resumed run tries
    it again, and a later result supersedes the error line (:func:`latest_records`).

    Attributes:
      done: ids of the frames with a result.
      failed: id → error text of the frames whose latest line is an error.
    """

    def __init__(self, path):
        self.path = pathlib.Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        records, good = read_results(self.path)
        self.done: set[str] = set()
        self.failed: dict[str, str] = {}
        for rec in records:
            self._note(rec)
        if self.path.exists() and self.path.stat().st_size != good:
            with open(self.path, "r+b") as f:
                f.truncate(good)
                f.flush()
                os.fsync(f.fileno())
        self._f = open(self.path, "ab")

    def _note(self, rec: dict) -> None:
        fid = rec["frame_id"]
        if "error" in rec:
            if fid not in self.done:
                self.failed[fid] = str(rec["error"])
        else:
            self.done.add(fid)
            self.failed.pop(fid, None)

    def write(self, record: dict) -> None:
        line = json.dumps(record, separators=(",", ":")).encode() + b"\n"
        self._f.write(line)
        self._f.flush()
        os.fsync(self._f.fileno())
        self._note(record)

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@dataclasses.dataclass
class RunSummary:
    """What a batch run did.

    Attributes:
      results_path: the results file.
      frames_total: frames asked for.
      frames_done_before: of those, frames with a result before the run.
      frames_run: frames this run tried.
      seconds: wall-clock time of the run.
      errors: (frame id, error) of the frames that failed in this run.
      frames_failed: frames asked for whose latest record is an error, after the run.
      first_error: (frame id, error) of the first of those in input order, or None.
    """

    results_path: str
    frames_total: int
    frames_done_before: int
    frames_run: int
    seconds: float
    errors: list = dataclasses.field(default_factory=list)
    frames_failed: int = 0
    first_error: tuple[str, str] | None = None

    def failure_note(self) -> str:
        """One line on the failed frames ("" when none failed)."""
        if not self.frames_failed:
            return ""
        fid, err = self.first_error
        return (
            f"{self.frames_failed} of {self.frames_total} frames failed; first, frame {fid}: "
            f'{err} (every error: the lines with an "error" key in {self.results_path})'
        )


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
        Frames whose latest line is an error are tried again.

    Returns:
      A :class:`RunSummary` (``frames_failed`` and ``failure_note()`` say what failed).

    Raises:
      FramesFailedError: no frame of ``frame_ids`` has a result and some failed; the
        message holds the first error and names the results file.
    """
    frame_ids = _check_run_args(frame_ids, batch_size, on_error)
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
        try:
            run = _process_batches(process, todo, load, writer, errors, batch_size, on_error, bar)
        finally:
            if bar is not None:
                bar.close()
        failed = [(f, writer.failed[f]) for f in frame_ids if f in writer.failed]
        succeeded = len(writer.done & set(frame_ids))
    summary = RunSummary(
        str(results_path),
        len(frame_ids),
        before,
        run,
        time.perf_counter() - t0,
        errors,
        frames_failed=len(failed),
        first_error=failed[0] if failed else None,
    )
    if failed and not succeeded:
        fid, err = failed[0]
        untried = len(frame_ids) - len(failed)
        raise FramesFailedError(
            f"no frame has a result: {len(failed)} of {len(frame_ids)} frames failed"
            + (f" and {untried} were not run" if untried else "")
            + f". First error, frame {fid}: {err} (every error: the lines with an "
            f'"error" key in {results_path})',
            summary,
        )
    return summary


def _process_batches(process, todo, load, writer, errors, batch_size, on_error, bar) -> int:
    """Loads, processes and writes ``todo`` in batches; returns the number of frames run."""
    run = 0
    for start in range(0, len(todo), batch_size):
        ids = todo[start : start + batch_size]
        frames, ok_ids = _load_frames(ids, load, writer, errors, on_error)
        out = process(frames) if frames else []
        _write_results(writer, ok_ids, out)
        run += len(ids)
        if bar is not None:
            bar.update(len(ids))
    return run


def _check_run_args(frame_ids, batch_size: int, on_error: str) -> list[str]:
    if on_error not in ("raise", "record"):
        raise ValueError(f"run_batch: on_error must be 'raise' or 'record', got {on_error!r}")
    if batch_size < 1:
        raise ValueError(f"run_batch: batch_size must be >= 1, got {batch_size}")
    frame_ids = [str(f) for f in frame_ids]
    if len(set(frame_ids)) != len(frame_ids):
        raise ValueError("run_batch: frame ids are not unique")
    return frame_ids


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


def latest_records(records: Iterable[dict]) -> list[dict]:
    """One record per frame, in first-appearance order: the first result of a frame, else
    its latest error line (a frame that failed and then ran has its result)."""
    best: dict[str, dict] = {}
    for rec in records:
        fid = rec["frame_id"]
        if fid not in best or "error" in best[fid]:
            best[fid] = rec
    return list(best.values())


def collect_results(out_dir) -> list[dict]:
    """All complete records of every results file in ``out_dir``, sorted by frame id.

    One record per frame (:func:`latest_records` over the files in name order): a frame
    written by several files (a run repeated with another process count) is taken from the
    first that has a result for it.
    """
    records = [
        rec
        for p in sorted(pathlib.Path(out_dir).glob("results*.jsonl"))
        for rec in read_results(p)[0]
    ]
    return sorted(latest_records(records), key=lambda r: r["frame_id"])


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

    Raises:
      FramesFailedError: none of this process's frames has a result and some failed (see
        :func:`run_batch`).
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


def truth_present(dataset) -> dict[str, bool]:
    """Which ground truth a dataset holds: {"2d": some image has a person with annotated
    keypoints, "3d": some frame has a 3D person}. A recording of one's own cameras
    (``mvpose_jax.data.importer``) holds neither."""
    has2d = any(
        not p.only_bbox and p.valid.any() for iid in dataset.images for p in dataset.persons2d(iid)
    )
    has3d = any(dataset.persons3d(fid) for fid in dataset.frame_ids)
    return {"2d": bool(has2d), "3d": bool(has3d)}


def evaluate_records(dataset, records: Sequence[dict], out_dir) -> dict:
    """The paper's metrics of pipeline results on the frames of ``dataset``.

    Writes the predictions files and ``errors.json`` (the failed frames and their errors,
    ``[]`` when none failed) into ``out_dir`` and scores the predictions with
    :mod:`mvpose_jax.evaluate` exactly as its CLI would, where the dataset has the truth
    to score against (:func:`truth_present`): 2D PCK needs annotated 2D keypoints, the 3D
    measures 3D persons; a measure without its truth is None.

    Returns:
      {"pck2d", "errors3d_initial", "errors3d", "detect3d", "detect3d_initial", "truth",
       "num_frames", "num_failed_frames", "failed_frames", "num_skeletons" (3D, final),
       "num_detections2d" (single-view), "errors_file", "stages", "files",
       "refinement_change" (:func:`mvpose_jax.evaluate.error_intervals` of the skeletons
       before and after refinement, paired; None without refinement or 3D truth),
       "refinement_spread" (:func:`mvpose_jax.evaluate.error_spread` of the same pairs:
       median, 90th percentile and share of joints off by > 50 cm)}.

    Raises:
      FramesFailedError: the records of the dataset's frames are all errors.
    """
    wanted = set(dataset.frame_ids)
    records = [r for r in latest_records(records) if r["frame_id"] in wanted]
    failed = [r for r in records if "error" in r]
    ok = [r for r in records if "error" not in r]
    errors_file = write_json_atomic(
        pathlib.Path(out_dir) / ERRORS_NAME,
        [{"frame_id": r["frame_id"], "error": r["error"]} for r in failed],
        indent=1,
    )
    if failed and not ok:
        raise FramesFailedError(
            f"no frame has a result: all {len(failed)} frames failed. First error, frame "
            f"{failed[0]['frame_id']}: {failed[0]['error']} (every error: {errors_file})"
        )
    paths = export_predictions(records, out_dir)
    stages = sorted({s for r in ok for s in r["stages"]}, key=STAGES.index)
    truth = truth_present(dataset)
    metrics = {
        "pck2d": evaluate.pck2d(dataset, paths["detections2d"]) if truth["2d"] else None,
        "truth": truth,
        "num_frames": len(ok),
        "num_failed_frames": len(failed),
        "failed_frames": [r["frame_id"] for r in failed],
        "num_skeletons": sum(len(r["skeletons"]) for r in ok),
        "num_detections2d": sum(len(r["detections2d"]) for r in ok),
        "errors_file": str(errors_file),
        "stages": stages,
        "files": paths,
    }
    for key, name in (
        ("errors3d_initial", "predictions3d_initial"),
        ("errors3d", "predictions3d"),
        ("detect3d", "predictions3d"),
        ("detect3d_initial", "predictions3d_initial"),
    ):
        fn = evaluate.errors3d if key.startswith("errors") else evaluate.detect3d
        metrics[key] = fn(dataset, paths[name]) if truth["3d"] else None
    metrics["refinement_change"] = None
    metrics["refinement_spread"] = None
    if truth["3d"] and "refine" in stages:
        pairs = evaluate.paired_errors3d(
            dataset,
            {"initial": paths["predictions3d_initial"], "refined": paths["predictions3d"]},
            "initial",
        )
        metrics["refinement_change"] = evaluate.error_intervals(
            pairs, ("initial", "refined"), "initial"
        )
        metrics["refinement_spread"] = evaluate.error_spread(pairs, ("initial", "refined"))
    return metrics
