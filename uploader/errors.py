"""How an upload request fails, in words a collector can read: TusError with its kind (whether waiting
helps), and Interrupted (a pause or shutdown asked for, not a failure). Raised by uploader/tus.py and
uploader/source.py; the worker (uploader/client.py) decides what each kind means for the queue."""
from __future__ import annotations

__all__ = ["AUTH", "CHECKSUM", "CONFLICT", "DISK_FULL", "GONE", "NETWORK", "REFUSED", "SERVER", "TRANSIENT",
           "Interrupted", "TusError"]

# TusError kinds. transient: wait (backoff) and try again; the others need something to change.
NETWORK, SERVER, DISK_FULL = "network", "server", "disk_full"  # transient
AUTH = "auth"  # the token: blocks every upload until the token file changes
GONE = "gone"  # the upload URL is unknown to the server (expired, server storage wiped): create anew
CONFLICT = "conflict"  # the server holds another file under this episode id
REFUSED = "refused"  # 400/413/other 4xx, a protocol violation: this file cannot go as it is
CHECKSUM = "checksum"
TRANSIENT = frozenset({NETWORK, SERVER, DISK_FULL})


class TusError(Exception):
    """A request did not succeed; str() is one line in plain words ("no network", "server refused the token")."""

    def __init__(self, message: str, kind: str, status: int | None = None, retry_after_s: float | None = None) -> None:
        super().__init__(message)
        self.kind = kind
        self.status = status
        self.retry_after_s = retry_after_s

    @property
    def transient(self) -> bool:
        return self.kind in TRANSIENT


class Interrupted(Exception):
    """keep_going() said stop (pause, shutdown) between two chunks, or pause_now() within one; the
    offset is where the server has it (a cut chunk without checksum: the bytes it received)."""
