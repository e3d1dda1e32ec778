"""The local control socket: newline-delimited JSON commands, so scripts, tests and the GUI drive a
running recorder with the same commands as the clicker.

Request: {"cmd": "start"}  ->  reply: {"ok": true, "result": ..., "status": {...}}
Commands: status, start, stop, toggle, delete_last, restore (episode_id), set_session (collector,
location, task), quit.
"""
from __future__ import annotations

import json
import logging
import socket
import socketserver
import threading
from pathlib import Path
from typing import Any, Callable

from recorder.recorder import CommandRefused, Recorder

log = logging.getLogger(__name__)
MAX_SOCKET_PATH = 107  # sun_path limit on Linux


class ControlError(RuntimeError):
    """The control socket cannot be used (no recorder there, path too long, another one running)."""


def perform(recorder: Recorder, action: str, args: dict[str, Any] | None = None) -> Any:
    """Carry out one action on the recorder; raises CommandRefused with the reason."""
    args = args or {}
    if action == "status":
        return None
    if action == "start":
        return recorder.start()
    if action == "stop":
        return recorder.stop().episode_id
    if action == "toggle":
        return recorder.toggle()
    if action == "delete_last":
        return recorder.delete_last()
    if action == "restore":
        return recorder.restore(str(args.get("episode_id", "")))
    if action == "set_session":
        recorder.set_session(str(args["collector"]), str(args["location"]), str(args["task"]))
        return None
    raise CommandRefused(f"unknown command {action!r}")


def _check_path(path: Path) -> None:
    if len(str(path)) > MAX_SOCKET_PATH:
        raise ControlError(f"control socket path is too long ({len(str(path))} > {MAX_SOCKET_PATH} characters): {path}")


class ControlServer:
    """Serves the control socket from its own thread; `on_quit` is called for the quit command."""

    def __init__(self, path: Path, recorder: Recorder, on_quit: Callable[[], None]) -> None:
        self.path = Path(path)
        _check_path(self.path)
        self._recorder = recorder
        self._on_quit = on_quit
        self._server: socketserver.ThreadingUnixStreamServer | None = None
        self._thread: threading.Thread | None = None

    def _claim_path(self) -> None:
        if not self.path.exists():
            return
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
                s.settimeout(1.0)
                s.connect(str(self.path))
        except (ConnectionRefusedError, FileNotFoundError, socket.timeout):
            self.path.unlink(missing_ok=True)  # a stale socket of a recorder that died; not data
            return
        raise ControlError(f"another recorder is already running on {self.path}")

    def start(self) -> None:
        self._claim_path()
        recorder, on_quit = self._recorder, self._on_quit

        class Handler(socketserver.StreamRequestHandler):
            def handle(self) -> None:
                for line in self.rfile:
                    reply = _answer(recorder, line, on_quit)
                    self.wfile.write((json.dumps(reply, default=str) + "\n").encode())
                    self.wfile.flush()

        self._server = socketserver.ThreadingUnixStreamServer(str(self.path), Handler)
        self._server.daemon_threads = True
        self._thread = threading.Thread(target=self._server.serve_forever, name="control-socket", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self.path.unlink(missing_ok=True)
        if self._thread is not None:
            self._thread.join(2.0)


def _answer(recorder: Recorder, line: bytes, on_quit: Callable[[], None]) -> dict[str, Any]:
    try:
        req = json.loads(line)
        cmd = str(req.get("cmd", ""))
    except (ValueError, AttributeError):
        return {"ok": False, "error": "request is not a JSON object with a 'cmd'"}
    if cmd == "quit":
        on_quit()
        return {"ok": True, "result": "quitting"}
    try:
        result = perform(recorder, cmd, req)
        return {"ok": True, "result": result, "status": recorder.status().to_dict()}
    except CommandRefused as e:
        return {"ok": False, "error": str(e), "status": recorder.status().to_dict()}
    except (KeyError, TypeError) as e:
        return {"ok": False, "error": f"bad arguments for {cmd!r}: {e}"}


def send_command(path: Path, cmd: str, timeout: float = 15.0, **args: Any) -> dict[str, Any]:
    """Send one command to a running recorder and return its reply."""
    _check_path(Path(path))
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(timeout)
            s.connect(str(path))
            s.sendall((json.dumps({"cmd": cmd, **args}) + "\n").encode())
            buf = b""
            while not buf.endswith(b"\n"):
                chunk = s.recv(65536)
                if not chunk:
                    break
                buf += chunk
    except (FileNotFoundError, ConnectionRefusedError):
        raise ControlError(f"no recorder is running on {path}") from None
    except socket.timeout:
        raise ControlError(f"the recorder on {path} did not answer within {timeout:.0f} s") from None
    return json.loads(buf)
