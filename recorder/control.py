"""The local control socket: newline-delimited JSON commands, so scripts, tests and the GUI drive a
running recorder with the same commands as the clicker.

Request: {"cmd": "start"}  ->  reply: {"ok": true, "result": ..., "status": {...}}
Commands: status, start, stop, toggle, delete_last, restore (episode_id), set_session (collector,
location, task), quit; and for a window in another process: info (RecorderInfo), gui_poll
(status + the trigger actions queued for the window; marks a window attached), key (key: a
trigger key pressed in the window), latest (topics, since: the newest JPEG per image topic newer
than `since`, base64), tracking (the live cube check's state, marker corners included) and
upload_retry (the uploader beside the recorder tries again now; gui_poll carries its state as `upload`).

The socket is the recorder's remote control, so it must neither be open to other users (it is
created 0600 whatever the umask) nor be able to slow the recording down: request lines are capped,
idle connections time out and only a few connections are served at once (one thread each); the
rest are answered "busy" by the accept thread and closed, and `send_command` retries on that.
"""
from __future__ import annotations

import errno
import json
import logging
import os
import random
import socket
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable

from recorder.messages import CommandRefused
from recorder.recorder import Recorder
from recorder.window_commands import WINDOW_COMMANDS, WindowLink, window_answer

log = logging.getLogger(__name__)
MAX_SOCKET_PATH = 107  # sun_path limit on Linux
MAX_LINE = 65536  # bytes of one request line (without its newline)
MAX_CONNECTIONS = 8
IDLE_TIMEOUT_S = 30.0
EVICT_IDLE_S = 1.0  # when every slot is taken, a connection idle this long makes room for a new one
BACKLOG = 128
RETRY_S = 5.0  # how long send_command keeps trying a busy recorder
_STAGING_NAME_LEN = 12  # "/.XXXXXXXX/s": the temporary folder and name the socket is bound to first
_ACCEPT_POLL_S = 0.2  # how soon the accept thread notices stop()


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


def _encode(reply: dict[str, Any]) -> bytes:
    return (json.dumps(reply, default=str) + "\n").encode()


def _busy_reply(n: int) -> dict[str, Any]:
    return {"ok": False, "error": f"busy: {n} connections open"}


def _too_long_reply(max_line: int) -> dict[str, Any]:
    return {"ok": False, "error": f"request line longer than {max_line} bytes"}


class ControlServer:
    """Serves the control socket from its own thread; `on_quit` is called for the quit command,
    `window` serves a collector window in another process (recorder/window_commands.py).

    At most `max_connections` connections are served at once, each closed after `idle_timeout_s`
    without a request; a request line may hold `max_line` bytes. When every slot is taken, the
    connection idle longest (at least `evict_idle_s`) is closed to serve the new one, so clients
    that connect and go quiet cannot lock the scripts and `ctl` out; only when all are busy with a
    request is the newcomer told "busy"."""

    def __init__(
        self,
        path: Path,
        recorder: Recorder,
        on_quit: Callable[[], None],
        *,
        window: WindowLink | None = None,
        max_connections: int = MAX_CONNECTIONS,
        idle_timeout_s: float = IDLE_TIMEOUT_S,
        max_line: int = MAX_LINE,
        backlog: int = BACKLOG,
        evict_idle_s: float = EVICT_IDLE_S,
    ) -> None:
        self.path = Path(path)
        _check_path(self.path)
        folder = len(str(self.path.parent))
        if folder + _STAGING_NAME_LEN > MAX_SOCKET_PATH:
            raise ControlError(
                f"control socket folder path is too long ({folder} > {MAX_SOCKET_PATH - _STAGING_NAME_LEN} characters): "
                f"{self.path.parent}"
            )
        self._recorder = recorder
        self._on_quit = on_quit
        self._window = window or WindowLink()
        self.max_connections = max_connections
        self.idle_timeout_s = idle_timeout_s
        self.max_line = max_line
        self._backlog = backlog
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._lock = threading.Lock()
        self.evict_idle_s = evict_idle_s
        self._conns: dict[socket.socket, threading.Thread] = {}
        self._idle_since: dict[socket.socket, float] = {}  # waiting for a request since (monotonic s)
        self.evicted = 0  # idle connections closed to make room (for tests and diagnostics)
        self.refused = 0  # connections answered "busy" (for tests and diagnostics)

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
        except BlockingIOError:
            pass  # its backlog is full: a live recorder
        raise ControlError(f"another recorder is already running on {self.path}")

    def _bind(self) -> socket.socket:
        """Bind in a fresh 0700 folder, chmod 0600, then hard-link onto the final name: nobody else can
        connect before the mode is set (the umask is process-wide, so it is not touched), and link, unlike
        rename, fails when another recorder took the name meanwhile."""
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            staging = Path(tempfile.mkdtemp(prefix=".", dir=self.path.parent))
        except OSError as e:
            sock.close()
            raise ControlError(f"cannot create the control socket {self.path}: {e.strerror or e}") from None
        tmp = staging / "s"
        try:
            sock.bind(str(tmp))
            os.chmod(tmp, 0o600)
            sock.listen(self._backlog)  # before it is reachable: a refused connect would read as a stale socket
            try:
                os.link(tmp, self.path)
            except FileExistsError:
                raise ControlError(f"another recorder is already running on {self.path}") from None
            except OSError as e:
                if e.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.EMLINK, errno.EXDEV):
                    raise
                if self.path.exists():  # a file system without hard links: rename, checked first
                    raise ControlError(f"another recorder is already running on {self.path}") from None
                os.rename(tmp, self.path)
        except ControlError:
            sock.close()
            raise
        except OSError as e:
            sock.close()
            raise ControlError(f"cannot create the control socket {self.path}: {e.strerror or e}") from None
        finally:
            tmp.unlink(missing_ok=True)
            staging.rmdir()
        return sock

    def start(self) -> None:
        self._claim_path()
        self._sock = self._bind()
        self._sock.settimeout(_ACCEPT_POLL_S)
        self._stopping.clear()
        self._thread = threading.Thread(target=self._accept_loop, name="control-socket", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(2.0)
        if self._sock is not None:
            self._sock.close()
            self._sock = None
            self.path.unlink(missing_ok=True)
        with self._lock:
            conns = dict(self._conns)
        for conn in conns:
            try:
                conn.shutdown(socket.SHUT_RD)  # wakes its reader; a reply being written still goes out
            except OSError:
                pass
        deadline = time.monotonic() + 2.0
        for t in conns.values():
            t.join(max(0.0, deadline - time.monotonic()))

    def _accept_loop(self) -> None:
        sock = self._sock
        assert sock is not None
        while not self._stopping.is_set():
            try:
                conn, _ = sock.accept()
            except socket.timeout:
                continue
            except OSError as e:  # e.g. out of file descriptors: keep serving, without spinning
                if self._stopping.is_set():
                    return
                log.warning("control socket: accept failed: %s", e.strerror or e)
                self._stopping.wait(0.1)
                continue
            with self._lock:
                full = len(self._conns) >= self.max_connections and not self._evict_one()
                if not full:
                    t = threading.Thread(target=self._serve, args=(conn,), name="control-conn", daemon=True)
                    self._conns[conn] = t
                    t.start()  # under the lock, so stop() never joins a thread that has not started
            if full:
                self._refuse(conn)

    def _evict_one(self) -> bool:
        """Close the connection idle longest, if one has been idle `evict_idle_s`; under the lock."""
        now = time.monotonic()
        idle = [(since, c) for c, since in self._idle_since.items() if now - since >= self.evict_idle_s]
        if not idle:
            return False
        _, victim = min(idle, key=lambda x: x[0])
        self._conns.pop(victim, None)  # its slot is free now; its thread ends on the shutdown below
        self._idle_since.pop(victim, None)
        try:
            victim.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.evicted += 1
        return True

    def _refuse(self, conn: socket.socket) -> None:
        """Answer "busy" from the accept thread without ever blocking it, then close."""
        self.refused += 1
        try:
            conn.setblocking(False)
            conn.send(_encode(_busy_reply(self.max_connections)))
        except OSError:
            pass  # the client is gone already
        finally:
            conn.close()

    def _serve(self, conn: socket.socket) -> None:
        try:
            conn.settimeout(self.idle_timeout_s)  # also bounds a reply the client never reads
            with conn.makefile("rb") as rfile:
                while True:
                    with self._lock:
                        self._idle_since[conn] = time.monotonic()
                    line = rfile.readline(self.max_line + 1)  # reads no more than that (plus a buffer)
                    with self._lock:
                        self._idle_since.pop(conn, None)  # busy with a request: never evicted mid-way
                    if not line:
                        return
                    if len(line) > self.max_line and not line.endswith(b"\n"):
                        conn.sendall(_encode(_too_long_reply(self.max_line)))
                        return
                    conn.sendall(_encode(_answer(self._recorder, line, self._on_quit, self._window)))
        except OSError:
            pass  # idle timeout, or the client went away: nothing to answer
        finally:
            with self._lock:
                self._conns.pop(conn, None)
                self._idle_since.pop(conn, None)
            conn.close()


def _answer(recorder: Recorder, line: bytes, on_quit: Callable[[], None], window: WindowLink) -> dict[str, Any]:
    try:
        req = json.loads(line)
        cmd = str(req.get("cmd", ""))
    except RecursionError:
        return {"ok": False, "error": "request is not a JSON object with a 'cmd' (nested too deeply)"}
    except (ValueError, AttributeError):
        return {"ok": False, "error": "request is not a JSON object with a 'cmd'"}
    if cmd == "quit":
        on_quit()
        return {"ok": True, "result": "quitting"}
    try:
        if cmd in WINDOW_COMMANDS:
            return window_answer(recorder, window, cmd, req)
        result = perform(recorder, cmd, req)
        return {"ok": True, "result": result, "status": recorder.status().to_dict()}
    except CommandRefused as e:
        return {"ok": False, "error": str(e), "status": recorder.status().to_dict()}
    except (KeyError, TypeError) as e:
        return {"ok": False, "error": f"bad arguments for {cmd!r}: {e}"}
    except Exception as e:  # a bug must not leave the client without an answer
        log.exception("control command %r failed", cmd)
        return {"ok": False, "error": f"{cmd!r} failed: {type(e).__name__}: {e}"}


def _is_busy(reply: dict[str, Any]) -> bool:
    return reply.get("ok") is False and str(reply.get("error", "")).startswith("busy:")


def _exchange(path: Path, request: bytes, timeout: float) -> dict[str, Any] | None:
    """One connection: send, read one reply line. None when the recorder's backlog is full."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout)
        try:
            s.connect(str(path))
        except BlockingIOError:  # EAGAIN: the listen backlog is full
            return None
        try:
            s.sendall(request)
        except (BrokenPipeError, ConnectionResetError):
            pass  # refused as busy before the request went out: the reply is still there to read
        buf = bytearray()  # no cap on the reply: `latest` carries camera frames (a 720p JPEG is ~200 KB)
        while not buf.endswith(b"\n"):
            try:
                chunk = s.recv(65536)
            except ConnectionResetError:
                break
            if not chunk:
                break
            buf += chunk
    if not buf:
        raise ControlError(f"the recorder on {path} closed the connection without answering")
    try:
        return json.loads(buf)
    except ValueError:
        raise ControlError(f"the recorder on {path} sent a reply that is not JSON") from None


def send_command(path: Path, cmd: str, timeout: float = 15.0, *, retry_s: float = RETRY_S, **args: Any) -> dict[str, Any]:
    """Send one command to a running recorder and return its reply.

    A busy recorder (listen backlog full, or every connection slot taken) is retried for `retry_s`
    seconds with a short randomised backoff, so concurrent callers take turns instead of failing."""
    _check_path(Path(path))
    request = (json.dumps({"cmd": cmd, **args}) + "\n").encode()
    deadline = time.monotonic() + retry_s
    delay = 0.01
    while True:
        try:
            reply = _exchange(Path(path), request, timeout)
        except (FileNotFoundError, ConnectionRefusedError):
            raise ControlError(f"no recorder is running on {path}") from None
        except PermissionError:
            raise ControlError(f"not allowed to use {path}: the recorder there runs as another user") from None
        except socket.timeout:
            raise ControlError(f"the recorder on {path} did not answer within {timeout:.0f} s") from None
        except OSError as e:
            raise ControlError(f"cannot talk to the recorder on {path}: {e.strerror or e}") from None
        if reply is not None and not _is_busy(reply):
            return reply
        if time.monotonic() + delay > deadline:
            why = reply["error"] if reply is not None else "its connection queue is full"
            raise ControlError(f"the recorder on {path} stayed busy for {retry_s:.0f} s ({why})")
        time.sleep(delay * (0.5 + random.random()))  # jitter: callers refused together do not retry together
        delay = min(delay * 2, 0.2)
