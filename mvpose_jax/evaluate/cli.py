"""The evaluation command line: ``python -m mvpose_jax.evaluate pck2d|errors3d|detect3d``."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from mvpose_jax.evaluate.detection3d import detect3d, format_detect3d
from mvpose_jax.evaluate.match3d import MAX_DIST_MM
from mvpose_jax.evaluate.part_errors import errors3d, format_errors3d
from mvpose_jax.evaluate.pck import format_pck, pck2d
from mvpose_jax.evaluate.results import KEYPOINT_SOURCES
from mvpose_jax.files import write_json

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m mvpose_jax.evaluate", description="MVOR evaluation protocols"
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("pck2d", help="MVOR 2D PCK of 2D detections")
    p.add_argument("--gt", required=True, help="MVOR annotation JSON")
    p.add_argument("--dt", required=True, help="COCO-style detection results JSON")
    p.add_argument("--thresh", type=float, default=0.2)
    p.add_argument(
        "--keypoints",
        choices=KEYPOINT_SOURCES,
        default="auto",
        help="which keypoints of an entry to read: auto = coco_keypoints when present (as "
        "MVOR's script, neck at the shoulders' mid-point), else keypoints (10 joints)",
    )
    p.add_argument("--json", default=None, help="write the numbers here")
    for name, text in (
        ("errors3d", "3D part error by supporting views (Table 2)"),
        ("detect3d", "3D detection precision-recall and AP"),
    ):
        p = sub.add_parser(name, help=text)
        p.add_argument("--gt", required=True, help="MVOR annotation JSON")
        p.add_argument("--pred", required=True, help="3D predictions JSON")
        p.add_argument(
            "--max-dist", type=float, default=MAX_DIST_MM, help="head/neck distance of a match, mm"
        )
        p.add_argument("--json", default=None, help="write the numbers here")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Runs one protocol, prints its table and writes its numbers (``--json``); returns the
    exit status (2 with the message on stderr for bad input)."""
    args = _parser().parse_args(argv)
    try:
        if args.command == "pck2d":
            res = pck2d(args.gt, args.dt, args.thresh, keypoints=args.keypoints)
            print(format_pck(res))
        elif args.command == "errors3d":
            res = errors3d(args.gt, args.pred, max_dist_mm=args.max_dist)
            print(format_errors3d(res))
        else:
            res = detect3d(args.gt, args.pred, max_dist_mm=args.max_dist)
            print(format_detect3d(res))
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.json:
        write_json(args.json, res, indent=1)
    return 0
