"""The sha256 of each upload's data file, computed by a child process while the file is written.

Why a process: in the server, hashing in a worker thread costs far more than its CPU time. Every
hash call hands the interpreter lock back and forth with the event loop that receives the bytes,
and on the 2-core VM this was measured on each handoff stalled the loop (benchmarks/bench_ingest.py:
throughput fell to 0.6-0.8x a plain PUT, against about 1.0x with no hash at all). The child has a lock
of its own and reads what was written back from the page cache.

The parent tells the child, in order, which byte ranges of a file were written under a key (the
upload id); the child keeps a running sha256 per key and answers a digest only when its ranges cover
the file from byte 0 without a gap and every byte could be read. Anything else (a range out of order,
a short read, a child that died or was replaced) makes the digest unknown, and the caller reads the
file back itself: a wrong digest is never given, at worst a slow one.

Lines on the child's stdin (the path last, so it may contain spaces):
    F <key> <offset> <length> <path>   hash these bytes next (offset 0 starts a key)
    S <key>                            remember the state here (the last committed byte)
    R <key>                            go back to the remembered state
    D <key> <length>                   answer "<key> <hex>" or "<key> -"; the key is forgotten
    X <key>                            forget the key
"""
from __future__ import annotations

import hashlib
import logging
import os
import select
import signal
import subprocess
import sys
import threading
from pathlib import Path

log = logging.getLogger(__name__)

ANSWER_TIMEOUT_S = 300.0  # a digest waits for every range fed before it (GBs at worst)


class HashWorker:
    """The parent's side: one child process for all uploads of a server, started on first use.
    Thread-safe. feed(), snapshot(), restore() and digest() may block when the child is far behind
    (its pipe is full): back-pressure on the writer threads that call them. forget() never blocks,
    as the event loop calls it (removing an expired upload): the key is dropped at once and the
    child told with the next line sent."""

    def __init__(self) -> None:
        self._proc: subprocess.Popen | None = None
        self._keys: set[str] = set()  # keys the current child holds from byte 0
        self._send_lock = threading.Lock()
        self._ask_lock = threading.Lock()
        self._forgotten: list[str] = []  # keys to drop, under _forget_lock
        self._forget_lock = threading.Lock()
        self._closed = False

    def feed(self, key: str, path: Path, offset: int, length: int) -> bool:
        """Bytes [offset, offset + length) of `path` were written and come next for `key`. False when
        the child cannot give this key's digest any more (the caller then reads the file back)."""
        if "\n" in str(path):  # a line of its own would break the protocol: read back instead
            return False
        with self._send_lock:
            self._drop_forgotten()
            if offset == 0:
                if not self._alive() and not self._start():
                    return False
                self._keys.add(key)
            elif key not in self._keys or not self._alive():
                return False
            return self._send(f"F {key} {offset} {length} {path}\n")

    def snapshot(self, key: str) -> None:
        """What was fed so far is committed: `restore` comes back here."""
        with self._send_lock:
            self._drop_forgotten()
            if key in self._keys:
                self._send(f"S {key}\n")

    def restore(self, key: str) -> bool:
        """Go back to the last snapshot (or byte 0); False when the key is lost."""
        with self._send_lock:
            self._drop_forgotten()
            return key in self._keys and self._send(f"R {key}\n")

    def forget(self, key: str) -> None:
        """The key is done with (its upload removed, or a cut the child cannot follow). Never blocks."""
        with self._forget_lock:
            self._forgotten.append(key)
        if self._send_lock.acquire(blocking=False):  # tell the child now when nobody is sending
            try:
                self._drop_forgotten()
            finally:
                self._send_lock.release()

    def digest(self, key: str, length: int) -> str | None:
        """The sha256 (hex) of the key's `length` bytes, or None when the child cannot vouch for them."""
        with self._ask_lock:
            with self._send_lock:
                self._drop_forgotten()
                if key not in self._keys or not self._send(f"D {key} {length}\n"):
                    return None
                self._keys.discard(key)
                proc = self._proc
                # Our own handle on the answer pipe: another thread may stop this child (and its fd
                # number be reused) while we wait; a dead child's pipe just ends.
                answer_fd = os.dup(proc.stdout.fileno())  # type: ignore[union-attr]
            try:
                answer = self._read_line(proc, answer_fd)
            finally:
                os.close(answer_fd)
        parts = answer.split()
        if len(parts) != 2 or parts[0] != key or parts[1] == "-":
            return None
        return parts[1]

    def close(self) -> None:
        with self._send_lock:
            self._closed = True
            self._stop()

    # -- the child process -----------------------------------------------------------------------

    def _alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def _start(self) -> bool:
        if self._closed:
            return False
        self._stop()
        try:
            self._proc = subprocess.Popen([sys.executable, "-m", __name__], stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE, bufsize=0, close_fds=True)
        except OSError as e:
            log.warning("cannot start the hashing process (%s); uploads are hashed by reading them back", e)
            self._proc = None
            return False
        return True

    def _drop_forgotten(self) -> None:
        """Under _send_lock: the keys forget() was given leave the set, and the child is told."""
        with self._forget_lock:
            keys, self._forgotten = self._forgotten, []
        for key in keys:
            if key in self._keys:
                self._keys.discard(key)
                if self._proc is not None:
                    self._send(f"X {key}\n")

    def _stop(self) -> None:
        proc, self._proc = self._proc, None
        self._keys.clear()
        if proc is None:
            return
        try:
            proc.stdin.close()
            proc.wait(5)
        except (OSError, subprocess.TimeoutExpired):
            proc.kill()
            proc.wait()
        proc.stdout.close()

    def _send(self, line: str) -> bool:
        """Under _send_lock. A child that cannot take the line is stopped: its keys are lost."""
        try:
            data = memoryview(line.encode("utf-8"))
            while data:  # a pipe takes a short line whole; the loop is for form
                data = data[self._proc.stdin.write(data):]  # type: ignore[union-attr]
            return True
        except (OSError, ValueError, AttributeError):
            log.warning("the hashing process is gone; uploads in progress will be hashed by reading them back")
            self._stop()
            return False

    def _read_line(self, proc: subprocess.Popen, fd: int) -> str:
        """One answer line of `proc` from `fd` (under _ask_lock), or '' when it does not come in time."""
        poller = select.poll()  # not select(): it cannot watch fds >= 1024
        poller.register(fd, select.POLLIN)
        out = b""
        try:
            while not out.endswith(b"\n"):
                piece = os.read(fd, 256) if poller.poll(ANSWER_TIMEOUT_S * 1000) else b""
                if not piece:
                    raise OSError("no answer")
                out += piece
        except OSError:
            log.warning("the hashing process did not answer; it is restarted")
            with self._send_lock:
                if self._proc is proc:
                    self._stop()
            return ""
        return out.decode("utf-8", "replace")


class _Key:
    """The child's state for one key."""

    def __init__(self, path: str) -> None:
        self.path = path
        self.fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
        self.hasher = hashlib.sha256()
        self.offset = 0
        self.saved = (self.hasher.copy(), 0)
        self.spoiled = False

    def add(self, path: str, offset: int, length: int, buf: memoryview) -> None:
        if self.spoiled:
            return
        if path != self.path or offset != self.offset:
            self.spoiled = True
            return
        while length:
            n = os.preadv(self.fd, [buf[:min(length, len(buf))]], offset)
            if n <= 0:  # the file is shorter than what was fed (cut back meanwhile)
                self.spoiled = True
                return
            self.hasher.update(buf[:n])
            offset += n
            length -= n
        self.offset = offset

    def close(self) -> None:
        os.close(self.fd)


def child_main() -> None:
    """The child: read commands until stdin closes (the parent's close, or its death)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C in the server's terminal is the parent's to handle
    buf = memoryview(bytearray(1 << 20))
    keys: dict[str, _Key] = {}
    out = sys.stdout.buffer
    for raw in sys.stdin.buffer:
        parts = raw.decode("utf-8", "replace").rstrip("\n").split(" ", 4)
        op, key = parts[0], parts[1] if len(parts) > 1 else ""
        try:
            if op == "F" and len(parts) == 5:
                offset, length, path = int(parts[2]), int(parts[3]), parts[4]
                if offset == 0:
                    old = keys.pop(key, None)
                    if old is not None:
                        old.close()
                    keys[key] = _Key(path)
                if key in keys:
                    keys[key].add(path, offset, length, buf)
            elif op == "S" and key in keys and not keys[key].spoiled:
                k = keys[key]
                k.saved = (k.hasher.copy(), k.offset)
            elif op == "R" and key in keys:
                k = keys[key]
                k.hasher, k.offset = k.saved[0].copy(), k.saved[1]
                k.spoiled = False
            elif op == "D" and len(parts) == 3:
                k = keys.pop(key, None)
                good = k is not None and not k.spoiled and k.offset == int(parts[2])
                out.write(f"{key} {k.hasher.hexdigest() if good else '-'}\n".encode())  # type: ignore[union-attr]
                out.flush()
                if k is not None:
                    k.close()
            elif op == "X":
                k = keys.pop(key, None)
                if k is not None:
                    k.close()
        except OSError:  # the file is gone or unreadable: this key's digest is unknown
            k = keys.get(key)
            if k is not None:
                k.spoiled = True


if __name__ == "__main__":
    child_main()
