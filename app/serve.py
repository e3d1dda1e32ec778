"""`dexwild serve`: the ingest server (trainer/ingest, docs/UPLOAD.md).

Wired in app/cli.py (build_parser):
    from app.serve import add_arguments as serve_arguments, main as serve_main
    sv = sub.add_parser("serve", help="the ingest server: receives episodes from the uploaders (tus)")
    serve_arguments(sv)
    sv.set_defaults(func=serve_main)
It also runs as `python -m app.serve --config configs/server.yaml`.

    dexwild serve --config configs/server.yaml   # uvicorn on the configured host and port
    dexwild serve --new-token DEVICE             # a device token, printed once, and its config line
"""
from __future__ import annotations

import argparse
import logging
import sys

from yamlconfig import ConfigError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="server config (YAML), e.g. configs/server.yaml")
    p.add_argument("--new-token", metavar="DEVICE", help="print a new token for DEVICE and its config line, then exit")
    p.add_argument("--new-viewer-token", metavar="NAME",
                   help="print a new dashboard login for NAME (the token is the password) and its config line, then exit")
    p.add_argument("--host", help="override the config's bind address")
    p.add_argument("--port", type=int, help="override the config's port")


def main(args: argparse.Namespace) -> int:
    from contract.names import NAME_PATTERN

    if args.new_token or args.new_viewer_token:
        from trainer.ingest.tokens import new_token_text

        name = args.new_token or args.new_viewer_token
        if not NAME_PATTERN.fullmatch(name) or len(name) > 64:
            print(f"dexwild: error: {name!r} is not a name (letters, digits, '_', '.', '-')", file=sys.stderr)
            return 2
        sys.stdout.write(new_token_text(name, viewer=not args.new_token))
        return 0
    if not args.config:
        print("dexwild: error: serve needs --config <server.yaml> (or --new-token DEVICE)", file=sys.stderr)
        return 2
    import uvicorn

    from trainer.ingest.config import load_server_config
    from trainer.ingest.server import build_app

    config = load_server_config(args.config)
    if args.host:
        config.host = args.host
    if args.port is not None:
        config.port = args.port
    if not config.tokens:
        logging.getLogger(__name__).warning("no device tokens in %s: every upload will be refused (401)", args.config)
    print(f"dexwild serve: store {config.store}, listening on http://{config.host}:{config.port}", flush=True)
    # One process: the per-upload write locks live in it (docs/UPLOAD.md). The keep-alive is long
    # enough for a client's HEAD-then-PATCH on one connection. On SIGTERM, PATCHes still streaming
    # get 10 s; then they are ended, keeping what is durable.
    uvicorn.run(build_app(config), host=config.host, port=config.port, log_level="info", timeout_keep_alive=30,
                timeout_graceful_shutdown=10, access_log=False)
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="dexwild serve", description="the DexWild ingest server")
    add_arguments(parser)
    ns = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        sys.exit(main(ns))
    except ConfigError as e:
        print(f"dexwild: error: {e}", file=sys.stderr)
        sys.exit(2)
