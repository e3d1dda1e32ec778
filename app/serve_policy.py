"""`dexwild serve-policy`: a trained policy answering the robot controller over a local socket
(trainer/infer, docs/TRAINING.md "Inference").

    dexwild serve-policy --checkpoint runs/tiny/checkpoints/step-00000200.pt [--socket PATH | --port N] [--ensemble K]

Prints `serving <model id> on <address>` once it listens, then answers until SIGINT or SIGTERM,
which stop it cleanly (connections closed, threads joined, the socket file removed).
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from app.argtypes import number, whole

DEFAULT_SOCKET = "dexwild-policy.sock"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True,
                   help="a checkpoint of `dexwild train` (step-*.pt), or a training out folder (its latest)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--socket", help=f"Unix socket path to listen on (default {DEFAULT_SOCKET})")
    where.add_argument("--port", type=whole(0, 65535, "port number"),
                       help="TCP port on 127.0.0.1 instead of a Unix socket (0: any free one)")
    p.add_argument("--ensemble", type=whole(0, 1024), default=0, metavar="K",
                   help="temporal ensembling over the newest K chunks of each connection (default 0: off)")
    p.add_argument("--ensemble-coefficient", type=number(0, 100), default=0.01, metavar="M",
                   help="ensembling weights exp(-M i), i = 0 the oldest prediction (default 0.01, ACT's)")
    p.add_argument("--hz", type=number(1, 1000), default=None, help="the policy rate: chunk steps are 1/hz apart "
                   "(default: the training datasets' policy_hz, which the checkpoint carries; 30)")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto (default cpu)")
    p.add_argument("--no-ema", action="store_true", help="serve the trained weights, not their EMA")
    p.add_argument("--threads", type=whole(0, 1024), default=0, help="torch threads for a CPU policy (default 0: torch's own)")
    p.add_argument("--max-clients", type=whole(1, 1024), default=4, help="connections served at once (default 4)")


def main(args: argparse.Namespace) -> int:
    import torch

    from trainer.infer.ensemble import EnsembleConfig
    from trainer.infer.runner import PolicyRunner
    from trainer.infer.server import PolicyServer, ServerError
    from trainer.train.checkpoint import CheckpointError

    if args.threads:
        torch.set_num_threads(args.threads)
    address = args.port if args.port is not None else Path(args.socket or DEFAULT_SOCKET)
    try:
        runner = PolicyRunner.load(args.checkpoint, device=args.device, use_ema=not args.no_ema, hz=args.hz)
        server = PolicyServer(runner, address, EnsembleConfig(args.ensemble, args.ensemble_coefficient),
                              max_clients=args.max_clients).start()
    except (CheckpointError, ServerError) as e:
        print(f"dexwild: error: {e}", file=sys.stderr)
        return 2
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    where = f"127.0.0.1:{server.address}" if isinstance(server.address, int) else str(server.address)
    print(f"serving {runner.model_id} on {where}", flush=True)
    try:
        stop.wait()
    finally:
        server.stop()
        for s, handler in previous.items():
            signal.signal(s, handler)
    print(f"stopped after {server.served} answers", flush=True)
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="dexwild serve-policy", description="serve a DexWild policy to a robot")
    add_arguments(parser)
    sys.exit(main(parser.parse_args()))
