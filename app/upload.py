"""`dexwild upload --config rig.yaml [--once]`: ship the data root's finished episodes to the ingest
server in the foreground, with a progress bar on stderr (docs/UPLOAD.md, "Client").

Wired in app/cli.py (build_parser):

    from app.upload import add_arguments as upload_arguments, main as upload_main
    up = sub.add_parser("upload", help="send finished episodes to the ingest server (resumable, verified)")
    upload_arguments(up)
    up.set_defaults(func=upload_main)

It also runs as `python -m app.upload --config rig.yaml`.

The settings are the rig config's `upload:` section (app/config.py resolves its paths).
"""
from __future__ import annotations

import argparse
import os
import signal
import sys
import time
from pathlib import Path

from app.config import load_rig_config
from app.headless import UsageError
from uploader.client import Uploader, UploadState
from uploader.config import UploadConfig

__all__ = ["add_arguments", "load_upload_settings", "main"]


def load_upload_settings(config: Path, data_root: Path | None = None) -> tuple[Path, UploadConfig]:
    """(data root, upload settings) of a rig config; UsageError when it has no `upload:` section."""
    rig = load_rig_config(config, data_root)
    if rig.upload is None:
        raise UsageError(f"{config} has no upload: section (server_url, token_file; see docs/UPLOAD.md)")
    return rig.data_root, rig.upload


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="rig config (YAML) with an upload: section")
    p.add_argument("--data-root", help="override the config's data_root")
    p.add_argument("--once", action="store_true",
                   help="exit when every episode is verified or failed, or sent to a server that cannot confirm "
                        "it (0: all verified, 1: some failed or unconfirmed)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar; a line per change instead")


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} GB"


def status_line(s: UploadState, width: int = 24) -> str:
    """One line: bar, bytes, rate, counts, and what holds it up."""
    share = s.bytes_done / s.bytes_total if s.bytes_total else 1.0
    filled = int(round(share * width))
    line = (f"upload [{'#' * filled}{'-' * (width - filled)}] {share:4.0%} {_size(s.bytes_done)}/{_size(s.bytes_total)}"
            f" {_size(s.rate_bps)}/s | {s.queued} queued, {s.uploading} uploading, {s.done} done, {s.failed} failed")
    if s.blocked:
        line += f" | stopped: {s.blocked}"
    elif s.paused:
        line += f" | paused ({s.paused})"
    elif s.retry_in_s > 0:
        line += f" | {s.last_error}; retry in {s.retry_in_s:.0f} s"
    return line


class _Bar:
    """A bar redrawn in place on a terminal; elsewhere (a log file, systemd) a line when something changes."""

    def __init__(self, stream, enabled: bool) -> None:
        self.stream, self.tty = stream, enabled and stream.isatty()
        self._last_key: tuple | None = None

    def show(self, s: UploadState) -> None:
        if self.tty:
            self.stream.write("\r\x1b[K" + status_line(s)[:max(20, _columns() - 1)])
            self.stream.flush()
            return
        key = (s.queued, s.uploading, s.done, s.failed, s.blocked, s.paused, s.last_error)
        if key != self._last_key:
            self._last_key = key
            print(status_line(s), file=self.stream, flush=True)

    def end(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _columns() -> int:
    try:
        return os.get_terminal_size(sys.stderr.fileno()).columns
    except OSError:
        return 120


def main(args: argparse.Namespace) -> int:
    root, config = load_upload_settings(Path(args.config), Path(args.data_root) if args.data_root else None)
    if not root.is_dir():
        raise UsageError(f"{root}: no such data folder")
    from uploader.client import UploaderBusy
    from uploader.config import TokenError
    from uploader.queue import QueueError

    uploader = Uploader(root, config)
    try:
        uploader.start()
    except (UploaderBusy, TokenError, QueueError) as e:
        print(f"dexwild: error: {e}", file=sys.stderr)
        return 2
    # systemd and `kill` stop with SIGTERM: finish like Ctrl-C (the queue is durable either way).
    def on_term(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_term)
    bar = _Bar(sys.stderr, not args.no_progress)
    code = 0
    try:
        while True:
            s = uploader.state()
            bar.show(s)
            if args.once and s.blocked:
                code = 1
                break
            if args.once and uploader.idle():
                s = uploader.state()
                bar.show(s)
                code = 1 if s.failed or any(e.state == "verifying" for e in s.episodes) else 0
                break
            time.sleep(0.5)
    except KeyboardInterrupt:
        code = 130
    finally:
        bar.end()
        signal.signal(signal.SIGTERM, previous)
        final = uploader.state()
        uploader.stop()
    for e in final.episodes:
        if e.state == "failed":
            print(f"  {e.episode_id}: failed: {e.last_error}", file=sys.stderr)
        elif e.state == "verifying" and args.once:
            print(f"  {e.episode_id}: {e.last_error or 'sent, not confirmed by the server yet'}", file=sys.stderr)
    for problem in final.problems:
        print(f"  skipped {problem}", file=sys.stderr)
    if final.blocked:
        print(f"dexwild: error: {final.blocked}", file=sys.stderr)
    return code


if __name__ == "__main__":
    from yamlconfig import ConfigError

    parser = argparse.ArgumentParser(prog="dexwild upload", description="send finished episodes to the ingest server")
    add_arguments(parser)
    try:
        sys.exit(main(parser.parse_args()))
    except (ConfigError, UsageError) as err:
        print(f"dexwild: error: {err}", file=sys.stderr)
        sys.exit(2)
