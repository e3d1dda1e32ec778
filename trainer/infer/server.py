"""The policy server: answers robot controllers over a local socket (docs/TRAINING.md "Inference").

One thread accepts, one thread per connection reads a request, answers it and waits for the next;
inference itself is one at a time (PolicyRunner's lock). Each connection has its own temporal
ensembler, so two robots never mix chunks. The socket is treated as hostile: sizes are bounded before
anything is allocated (wire.Limits), every field is checked, a bad request gets a one-line error
answer and the connection goes on (a broken frame: answered, then closed), at most `max_clients`
connections are served, and nothing a client sends stops the server. `stop()` wakes every thread
(a socketpair they all select on), closes every connection and joins the threads.
"""
from __future__ import annotations

import logging
import select
import socket
import stat
import threading
import time
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from trainer.infer.chunk import ActionChunk, Observation, ObservationError
from trainer.infer.client import Address
from trainer.infer.ensemble import EnsembleConfig, TemporalEnsembler
from trainer.infer.wire import IMAGE_PREFIX, Closed, Limits, WireError, encode, receive

log = logging.getLogger(__name__)


class ServerError(RuntimeError):
    """The server cannot start (address in use, not a socket); str() is one line."""


class Runner(Protocol):  # what the server needs of trainer.infer.runner.PolicyRunner
    hz: float

    def info(self) -> dict[str, Any]: ...
    def predict(self, obs: Observation) -> ActionChunk: ...


def _claim_stale(path: Path) -> None:
    """Remove the socket file at `path` only when nobody listens there. Only a refused connect means
    that: a full backlog (a live, busy server), a permission error (another user's) or a timeout do
    not, and removing a live server's socket would leave it running unreachable."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as probe:
        probe.settimeout(1.0)
        try:
            probe.connect(str(path))
        except ConnectionRefusedError:
            path.unlink(missing_ok=True)  # left by a server that died: nobody answers there
            return
        except FileNotFoundError:
            return  # gone meanwhile
        except (BlockingIOError, TimeoutError):
            pass  # its backlog is full: alive
        except OSError as e:
            raise ServerError(f"{path}: cannot tell whether a server listens there ({e.strerror or e}); "
                              f"choose another --socket") from None
    raise ServerError(f"{path}: another server is listening there (stop it, or choose another --socket)")


def _listen(address: Address) -> socket.socket:
    if isinstance(address, int):
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(("127.0.0.1", address))  # local only: the robot controller runs on this machine
        except OSError as e:
            sock.close()
            raise ServerError(f"cannot listen on 127.0.0.1:{address}: {e.strerror or e}") from None
    else:
        path = Path(address)
        if path.exists() or path.is_symlink():
            if not stat.S_ISSOCK(path.lstat().st_mode):
                raise ServerError(f"{path} exists and is not a socket (choose another --socket path)")
            _claim_stale(path)
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.bind(str(path))
        except OSError as e:
            sock.close()
            raise ServerError(f"cannot listen on {path}: {e.strerror or e}") from None
    sock.listen(16)
    return sock


def observation(header: dict[str, Any], arrays: dict[str, np.ndarray]) -> Observation:
    """A predict request's Observation; ObservationError names what is missing or unknown."""
    if "timestamp" not in header:
        raise ObservationError("timestamp: missing from the request header")
    if "ee_pose" not in arrays:
        raise ObservationError("ee_pose: missing from the request's arrays")
    unknown = [n for n in arrays if n != "ee_pose" and not n.startswith(IMAGE_PREFIX)]
    if unknown:
        raise ObservationError(f"{unknown[0][:60]}: unknown array (send ee_pose and image/<camera>)")
    images = {n[len(IMAGE_PREFIX):]: a for n, a in arrays.items() if n.startswith(IMAGE_PREFIX)}
    return Observation(images=images, ee_pose=arrays["ee_pose"], timestamp=header["timestamp"])


def chunk_message(chunk: ActionChunk, server_s: float) -> bytes:
    header = {"ok": True, "type": "chunk", "model_id": chunk.model_id, "timestamp": chunk.timestamp,
              "inference_ms": round(chunk.inference_s * 1000, 3), "server_ms": round(server_s * 1000, 3)}
    return encode(header, {"timestamps": np.asarray(chunk.timestamps, np.float64),
                           "ee_pose": np.asarray(chunk.ee_pose, np.float64),
                           "hand_joints": np.asarray(chunk.hand_joints, np.float64),
                           "relative": np.asarray(chunk.relative, np.float64),
                           "ensembled": np.asarray(chunk.ensembled, np.int64)})


def error_message(text: str) -> bytes:
    return encode({"ok": False, "error": " ".join(str(text).split())[:500]})


def _drain(conn: socket.socket, limit: int = 1 << 20, timeout_s: float = 1.0) -> None:
    """Half-close, then read (a bounded amount) what the peer still sends: closing with unread bytes
    would reset the connection and lose the error answer before the peer reads it."""
    try:
        conn.shutdown(socket.SHUT_WR)
        conn.settimeout(timeout_s)
        while limit > 0 and (data := conn.recv(min(limit, 65536))):
            limit -= len(data)
    except OSError:
        pass


class PolicyServer:
    """Serve `runner` on `address` (a Unix socket path, or a TCP port on 127.0.0.1; 0: any free port)."""

    def __init__(self, runner: Runner, address: Address, ensemble: EnsembleConfig = EnsembleConfig(),
                 limits: Limits = Limits(), max_clients: int = 4, idle_timeout_s: float | None = 600.0) -> None:
        self.runner, self.ensemble, self.limits = runner, ensemble, limits
        self.max_clients, self.idle_timeout_s = max_clients, idle_timeout_s
        self.info = runner.info()
        self._requested = address
        self._listener: socket.socket | None = None
        self._wake_r, self._wake_w = socket.socketpair()
        self._lock = threading.Lock()
        self._conns: dict[socket.socket, threading.Thread] = {}
        self._accept_thread: threading.Thread | None = None
        self._stopping = False
        self.served = 0  # requests answered (errors included)

    @property
    def address(self) -> Address:
        """Where it listens: the socket path, or the TCP port actually bound."""
        if isinstance(self._requested, int) and self._listener is not None:
            return int(self._listener.getsockname()[1])
        return self._requested

    def start(self) -> PolicyServer:
        self._listener = _listen(self._requested)
        self._accept_thread = threading.Thread(target=self._accept_loop, name="policy-accept", daemon=False)
        self._accept_thread.start()
        return self

    def stop(self) -> None:
        """Wake and join every thread, close every socket; the Unix socket file is removed."""
        with self._lock:
            if self._stopping:
                return
            self._stopping = True
            conns = list(self._conns.items())
        self._wake_w.send(b"x")  # never read: stays readable for every select
        if self._accept_thread is not None:
            self._accept_thread.join()
        for conn, _ in conns:
            try:
                conn.shutdown(socket.SHUT_RDWR)  # a thread blocked mid-message wakes up
            except OSError:
                pass
        for _, thread in conns:
            thread.join()
        if self._listener is not None:
            self._listener.close()
            if not isinstance(self._requested, int):
                Path(self._requested).unlink(missing_ok=True)
        self._wake_r.close()
        self._wake_w.close()

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *_: object) -> None:
        self.stop()

    # -- threads -----------------------------------------------------------------------------------
    def _accept_loop(self) -> None:
        assert self._listener is not None
        while True:
            ready, _, _ = select.select([self._listener, self._wake_r], [], [])
            if self._wake_r in ready:
                return
            try:
                conn, _ = self._listener.accept()
            except OSError:  # e.g. out of file descriptors: wait a moment (or for stop) instead of spinning
                select.select([self._wake_r], [], [], 0.1)
                continue
            with self._lock:
                busy = len(self._conns) >= self.max_clients or self._stopping
                if not busy:
                    thread = threading.Thread(target=self._serve, args=(conn,), name="policy-conn", daemon=False)
                    self._conns[conn] = thread
            if busy:
                self._refuse(conn)
            else:
                thread.start()

    def _refuse(self, conn: socket.socket) -> None:
        try:
            conn.settimeout(1.0)
            conn.sendall(error_message(f"server busy: {self.max_clients} clients already connected"))
        except OSError:
            pass
        conn.close()

    def _serve(self, conn: socket.socket) -> None:
        if conn.family == socket.AF_INET:
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        ensembler = TemporalEnsembler(self.ensemble, self.runner.hz, int(self.info["sides"]))
        try:
            while True:
                ready, _, _ = select.select([conn, self._wake_r], [], [], self.idle_timeout_s)
                if self._wake_r in ready or not ready:
                    return  # stopping, or idle too long
                try:
                    header, arrays = receive(conn, self.limits)
                except Closed:
                    return
                except WireError as e:
                    self._send(conn, error_message(str(e)))
                    if e.fatal:
                        _drain(conn)
                        return
                    continue
                self._send(conn, self._answer(header, arrays, ensembler))
        except OSError:
            pass  # the peer went away mid-answer (or stop() shut the socket)
        finally:
            with self._lock:
                self._conns.pop(conn, None)
            conn.close()

    def _send(self, conn: socket.socket, message: bytes) -> None:
        conn.settimeout(self.limits.frame_timeout_s)  # a peer that never reads cannot hold the thread forever
        conn.sendall(message)
        with self._lock:
            self.served += 1

    def _answer(self, header: dict[str, Any], arrays: dict[str, np.ndarray], ensembler: TemporalEnsembler) -> bytes:
        start = time.perf_counter()
        kind = header.get("type")
        try:
            if kind == "predict":
                obs = observation(header, arrays)
                chunk = self.runner.predict(obs)
                current = np.asarray(obs.ee_pose, np.float64).reshape(-1, chunk.ee_pose.shape[1])[-1]
                chunk = ensembler.add(chunk, current)
                return chunk_message(chunk, time.perf_counter() - start)
            if kind == "info":
                return encode({"ok": True, "type": "info", **self.info,
                               "ensemble": {"chunks": self.ensemble.chunks, "coefficient": self.ensemble.coefficient}})
            if kind == "reset":
                ensembler.reset()
                return encode({"ok": True, "type": "reset"})
            return error_message(f"type: {str(kind)[:40]!r} is not a request (predict, info, reset)")
        except ObservationError as e:
            return error_message(str(e))
        except Exception as e:  # noqa: BLE001 - one bad request must not take the server down
            log.exception("policy request failed")
            return error_message(f"internal error: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
