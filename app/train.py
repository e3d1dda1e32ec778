"""`dexwild train`: co-train a policy on human and robot datasets (trainer/train, docs/TRAINING.md "Training").

Wired in app/cli.py (build_parser):
    from app.train import add_arguments as train_arguments, main as train_main
    tr = sub.add_parser("train", help="co-train a policy on human + robot datasets")
    train_arguments(tr)
    tr.set_defaults(func=train_main)
It also runs as `python -m app.train ...`, which is how torchrun starts it on several GPUs:
    dexwild train --config configs/train/tiny.yaml [--resume] [--max-steps N]
    torchrun --standalone --nproc_per_node 8 -m app.train --config configs/train/spray_bottle.yaml --resume
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from app.argtypes import whole


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="training config (YAML), e.g. configs/train/tiny.yaml")
    p.add_argument("--resume", action="store_true", help="go on from the latest checkpoint in the config's out folder")
    p.add_argument("--max-steps", type=whole(1), metavar="N",
                   help="stop at step N (the learning-rate schedule still spans the config's steps)")
    p.add_argument("--out", help="override the config's out folder (relative to the working directory)")


def main(args: argparse.Namespace) -> int:
    from trainer.data import DataError
    from trainer.policy import EncoderWeightsError, PolicyConfigError
    from trainer.train import CheckpointError, TrainingError, load_train_config, train
    from trainer.train.ddp import DeviceError
    from yamlconfig import ConfigError

    try:
        config = load_train_config(args.config)
        if args.out:
            config.out = Path(args.out).expanduser().absolute()
        summary = train(config, resume=args.resume, max_steps=args.max_steps)
    except (ConfigError, DataError, CheckpointError, TrainingError, PolicyConfigError, EncoderWeightsError,
            DeviceError) as e:
        print(f"dexwild: error: {e}", file=sys.stderr)
        return 1 if isinstance(e, TrainingError) else 2
    except KeyboardInterrupt:
        print("dexwild train: interrupted; resume with --resume from the last checkpoint", file=sys.stderr)
        return 130
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps({"step": summary.step, "start_step": summary.start_step,
                          "last_loss": summary.losses[-1] if summary.losses else None,
                          "samples_per_s": round(summary.samples_per_s, 2),
                          "last_checkpoint": str(summary.last_checkpoint) if summary.last_checkpoint else None,
                          "validation": summary.validation}))
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="dexwild train", description="co-train a DexWild policy")
    add_arguments(parser)
    sys.exit(main(parser.parse_args()))
