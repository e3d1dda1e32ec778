"""The uploader in the recorder process (`dexwild record`, the process behind the collector's window):
started after the recorder opens, stopped with it, told what the recorder does, and shown to the window
as plain data (recorder.messages.UploadView) over the control socket.

Why here: the recorder and the window may not import uploader/ (tests/test_layers.py), and the
recorder process is the one that runs whether or not a window is attached, so it owns the Uploader.

What the uploader is told, and how: episodes start and stop by the pedal, the control socket (the
window, `ctl`), or the timed loop of `--episodes`, each through a different path. Rather than hook
every one, a watcher thread reads the recorder's status snapshot 4 times a second: a change of state,
of the episode "delete last" would trash, or of the last episode (a stop, a delete, a restore) makes
the uploader rescan the data root at once instead of at its next `scan_interval_s`. Pausing while
recording reads the recorder's own state (not the `.mcap.partial` file times the standalone
uploader has to guess from). The same thread refreshes the view the window polls, so a `gui_poll`
never waits for the upload queue's SQLite file.
"""
from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any, Callable

from recorder.messages import RecorderStatus, UploadView
from uploader import local
from uploader.client import Uploader, UploaderBusy, UploadState
from uploader.config import TokenError, UploadConfig
from uploader.queue import QueueError

__all__ = ["RecorderUploader", "upload_view"]

log = logging.getLogger(__name__)
WATCH_S = 0.25  # status read and view refreshed this often (the window polls at 10 Hz)
START_RETRY_S = 30.0  # an uploader that could not start (token file, another uploader) tries again this often
_PENDING = ("queued", "uploading", "verifying")
_DONE = ("verified", "removed_local")


class RecorderUploader:
    """`status`: the recorder's status snapshot (Recorder.status); `out`: where the process prints."""

    def __init__(self, data_root: Path, config: UploadConfig, status: Callable[[], RecorderStatus],
                 out: Callable[[str], None] = print, *, watch_s: float = WATCH_S,
                 start_retry_s: float = START_RETRY_S) -> None:
        self._status = status
        self._out = out
        self._watch_s = watch_s
        self._start_retry_s = start_retry_s
        probe = (lambda: status().state == "recording") if config.pause_while_recording else None
        self.uploader = Uploader(data_root, config, recording=probe)
        self.server_url = config.server_url
        self._lock = threading.Lock()
        self._starting = threading.Lock()  # the watcher and a Retry now must not start it twice
        self._start_error = ""  # why the uploader is not running ("" once it runs)
        self._busy = False  # the reason is another uploader on this data root, not a fault
        self._next_start = 0.0
        self._failing = False  # the latest attempt failed and nothing has got through since
        self._attempts = -1  # attempts summed over the queue at the last look (-1: not looked yet)
        self._progress = (0, 0)  # (verified episodes, bytes confirmed) at the last look
        self._batch: set[str] = set()  # episodes pending since the queue was last empty
        self._view: dict[str, Any] = UploadView("queued").to_dict()
        self._seen: tuple | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- the recorder process's side ----------------------------------------------------------------

    def start(self) -> None:
        """Start uploading; never raises for what a person must fix (the token file, another
        uploader): recording goes on, the window shows why, and it is tried again."""
        self._try_start()
        self._refresh()
        self._thread = threading.Thread(target=self._watch, name="upload-watch", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        with self._starting:  # a Retry now arriving from the socket meanwhile starts nothing after this
            self.uploader.stop()

    def view(self) -> dict[str, Any]:
        """The window's view (gui_poll's `upload`), as of the last refresh: never blocks."""
        with self._lock:
            return dict(self._view)

    def retry_now(self) -> None:
        """The window's Retry now: start again if not running, else retry failed episodes at once."""
        with self._lock:
            self._failing = False  # what follows says whether it worked
            self._attempts = -1
            not_running = bool(self._start_error)
        if not_running:
            self._try_start()
        else:
            self.uploader.retry_now()
        self._refresh()

    # -- the watcher thread -------------------------------------------------------------------------

    def _try_start(self) -> None:
        with self._starting:
            if not self._stop.is_set():
                self._start_once()

    def _start_once(self) -> None:
        try:
            self.uploader.start()
        except (UploaderBusy, TokenError, QueueError, OSError) as e:  # OSError: the lock or queue file
            with self._lock:
                first = str(e) != self._start_error
                self._start_error, self._busy = str(e), isinstance(e, UploaderBusy)
                self._next_start = time.monotonic() + self._start_retry_s
            if first:
                self._out(f"upload: not running: {e}")
            return
        with self._lock:
            self._start_error, self._busy = "", False
        self._out(f"upload: sending finished episodes to {self.server_url}")

    def _watch(self) -> None:
        local.lower_priority()  # as the uploader's own thread: the recorder's threads come first
        while not self._stop.wait(self._watch_s):
            try:
                self._look()
                self._refresh()
            except Exception:  # the watcher must outlive a bug: recording goes on regardless
                log.exception("upload watcher failed")

    def _look(self) -> None:
        """Rescan after a stop, a delete or a restore; start again when due."""
        st = self._status()
        seen = (st.state, st.deletable, st.last_episode.episode_id if st.last_episode else None)
        if seen != self._seen:
            # Also while the next episode records: a stop followed by a start within one look
            # shows only as a new last episode (scanning reads manifests, never the .partial).
            if self._seen is not None and (seen[1:] != self._seen[1:] or st.state == "idle"):
                self.uploader.rescan()
            self._seen = seen
        with self._lock:
            due = bool(self._start_error) and time.monotonic() >= self._next_start
        if due:
            self._try_start()

    def _refresh(self) -> None:
        with self._lock:
            error, busy = self._start_error, self._busy
        if error:
            view = UploadView("elsewhere" if busy else "failed", error=error).to_dict()
        else:
            view = self._follow(self.uploader.state())
        with self._lock:
            self._view = view

    def _follow(self, s: UploadState) -> dict[str, Any]:
        """The view of a snapshot, with what only a series of snapshots tells: whether the latest
        attempt failed (an attempt counted with nothing confirmed since), and the batch."""
        attempts = sum(e.attempts for e in s.episodes)
        progress = (sum(1 for e in s.episodes if e.state in _DONE), sum(e.bytes_done for e in s.episodes))
        pending = {e.episode_id for e in s.episodes if e.state in _PENDING}
        with self._lock:
            if 0 <= self._attempts < attempts:
                self._failing = True
            if progress[0] > self._progress[0] or progress[1] > self._progress[1]:
                self._failing = False
            self._attempts, self._progress = attempts, progress
            self._batch = self._batch | pending if pending else set()
            failing, batch = self._failing, self._batch
        return upload_view(s, failing, batch).to_dict()


def upload_view(s: UploadState, failing: bool = False, batch: set[str] | frozenset[str] = frozenset()) -> UploadView:
    """What the window shows of the uploader's snapshot. `failing`: the latest attempt failed and
    nothing got through since; `batch`: the episodes the progress bar counts."""
    counts = dict(queued=s.queued, uploading=s.uploading, unconfirmed=s.unconfirmed, done=s.done, failed=s.failed)
    in_batch = [e for e in s.episodes if e.episode_id in batch]
    progress = dict(batch_episodes=len(in_batch), batch_done=sum(1 for e in in_batch if e.state in _DONE),
                    bytes_total=sum(e.bytes_total for e in in_batch), bytes_done=sum(e.bytes_done for e in in_batch),
                    rate_bps=s.rate_bps, retry_in_s=round(s.retry_in_s, 1))
    pending = s.queued + s.uploading
    if s.blocked:
        phase, error = "failed", s.blocked
    elif pending and (failing or s.retry_in_s > 0):
        phase, error = "failed", s.last_error or next((e.last_error for e in s.episodes if e.last_error), "")
    elif pending and s.unconfirmed == pending:  # all sent; nobody there can say they were verified
        phase, error = "unconfirmed", ""
    elif pending and s.paused:
        phase, error = "queued", ""
    elif pending:
        phase, error = ("uploading" if s.current or s.uploading else "queued"), ""
    elif s.failed:
        phase = "failed"
        error = next((e.last_error for e in reversed(s.episodes) if e.state == "failed" and e.last_error), s.last_error)
    else:
        phase, error = "done", ""
    return UploadView(phase, error=error, paused=s.paused if pending else "", **counts, **progress)
