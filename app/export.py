"""`dexwild export`: training datasets in other stacks' formats (trainer/export, docs/TRAINING.md "LeRobot export").

    dexwild export lerobot --dataset store/datasets/robot-right.zarr --out exports/robot-right \
        [--repo-id dexwild/robot-right] [--fps 30] [--vcodec libsvtav1|h264|hevc] [--crf 30]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from app.argtypes import whole


def add_arguments(p: argparse.ArgumentParser) -> None:
    from trainer.export.video import CODECS

    formats = p.add_subparsers(dest="format", metavar="FORMAT", required=True)
    lr = formats.add_parser("lerobot", help="a LeRobot dataset (codebase v3.0: parquet + mp4, features, stats)")
    lr.add_argument("--dataset", required=True, help="a training dataset (.zarr) that `dexwild process` wrote")
    lr.add_argument("--out", required=True, help="the LeRobot dataset folder to create (must not exist or be empty)")
    lr.add_argument("--repo-id", help="the dataset's name on the LeRobot side (default: dexwild/<dataset name>)")
    lr.add_argument("--fps", type=whole(1), metavar="N",
                    help="frames per second; default and only accepted value: the dataset's policy_hz")
    lr.add_argument("--vcodec", choices=sorted(CODECS), default="libsvtav1",
                    help="video codec of the palm cameras (default libsvtav1, LeRobot's own)")
    lr.add_argument("--crf", type=whole(0, 63), default=30, help="video quality, lower is better (default 30, LeRobot's)")


def main(args: argparse.Namespace) -> int:
    from trainer.data.replay import DataError
    from trainer.export.lerobot import ExportConfig, ExportError, export_lerobot
    from trainer.export.video import VideoError, VideoSettings

    try:
        summary = export_lerobot(ExportConfig(
            dataset=Path(args.dataset).expanduser(), out=Path(args.out).expanduser(), repo_id=args.repo_id,
            fps=args.fps, video=VideoSettings(codec=args.vcodec, crf=args.crf)))
    except (DataError, ExportError, VideoError) as e:
        print(f"dexwild: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({"out": str(summary.out), "repo_id": summary.repo_id, "fps": summary.fps,
                      "episodes": summary.episodes, "frames": summary.frames, "videos": summary.video_keys,
                      "tasks": summary.tasks, "seconds": round(summary.seconds, 2)}))
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="dexwild export", description="export a DexWild training dataset")
    add_arguments(parser)
    sys.exit(main(parser.parse_args()))
