"""The uploader: one worker thread that ships the queue's episodes and waits for the server's word.

Per episode: the manifest, then the MCAP (tus, resumable), then the server's word that it is `stored`
with our sha256, in the last PATCH's answer or else from `GET /episodes/<id>` (asked until it comes);
only then is it verified. Rejected -> sent again from zero (counted);
trashed after something was sent -> `DELETE /episodes/<id>`. A network or server error stops all
requests for a backoff (exponential, jittered), not just this episode's: on a dead Wi-Fi every
episode would fail the same way. A refused token stops everything until the token file changes or
retry_now(). Local copies go only when verified, older than the retention and the disk is short.

Priority: the thread lowers its own nice value (+10) and I/O class (idle) by its Linux thread id
(os.setpriority(PRIO_PROCESS, native_id) and ioprio_set through psutil act on one task, i.e. one
thread, on Linux), so the recorder and GUI threads of the same process keep theirs. Not SCHED_IDLE:
a thread holding the GIL that is never scheduled would stall the recorder threads waiting for it.
"""
from __future__ import annotations

import hashlib
import logging
import sqlite3
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from contract.manifest import ManifestError, sha256_file
from contract.names import UnsafeName
from recorder.lock import DataRootBusy, DataRootLock
from uploader import local
from uploader.backoff import Backoff
from uploader.config import TokenError, TokenFile, UploadConfig
from uploader.queue import (DELETE_QUEUED, DELETED_SENT, FAILED, QUEUED, UPLOADING, VERIFIED, VERIFYING, QueueEntry,
                            UploadQueue)
from uploader.status import NOT_CONFIRMED, EpisodeView, UploadState, snapshot
from uploader.errors import AUTH, CHECKSUM, GONE, SERVER, Interrupted, TusError
from uploader.progress import Progress
from uploader.source import Source, TokenBucket
from uploader.tus import EpisodeWord, TusClient

__all__ = ["EpisodeView", "UploadState", "Uploader", "UploaderBusy"]

log = logging.getLogger(__name__)
LOCK_FILE = ".uploader.lock"
TOKEN_REFUSED = "server refused the token"


NOT_CONFIRMED_RETRY_S = 600.0  # asked again this often, in case the server is swapped for ours


class UploaderBusy(RuntimeError):
    """Another uploader already works on this data root; str() names it."""


class Uploader:
    def __init__(self, data_root: Path, config: UploadConfig, recording: Callable[[], bool] | None = None) -> None:
        """`recording`: says whether an episode is being recorded (the GUI passes the recorder's state);
        by default, with pause_while_recording, a `.mcap.partial` written to in the last seconds."""
        self.root = Path(data_root)
        self.config = config
        if recording is None and config.pause_while_recording:
            recording = lambda: local.recording_now(self.root)
        self._recording = recording
        self.queue: UploadQueue | None = None
        self._lock = threading.Lock()  # guards the in-memory fields below
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._client: TusClient | None = None
        self._token = TokenFile(config.token_file)
        self._user_paused = False
        self._blocked = ""
        self._backoff = Backoff(config.backoff_base_s, config.backoff_max_s)
        self._last_error = ""
        self._progress = Progress()
        self._rescan = True
        self._scanning = False
        self._next_scan = 0.0
        self._problems: tuple[str, ...] = ()
        self._final: UploadState | None = None
        self._file_lock = DataRootLock(self.root, "uploader")
        self._file_lock.path = self.root / LOCK_FILE

    # -- control (any thread) ----------------------------------------------------------------------

    def start(self) -> None:
        """Take the data root's uploader lock, read the token, start the worker. One-line errors:
        UploaderBusy, TokenError, uploader.queue.QueueError."""
        if self._thread is not None:
            return
        try:
            self._file_lock.acquire()
        except DataRootBusy as e:
            raise UploaderBusy(f"not uploading: {e}") from None
        try:
            token = self._token.read()
            self.queue = UploadQueue(self.root)
        except BaseException:
            self._file_lock.release()
            raise
        self._client = self._make_client(token)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="uploader", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        """Stop after the request under way (its socket is shut down, so a stalled one ends at once)."""
        self._stop.set()
        self._wake.set()
        if self._client is not None:
            self._client.abort()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        if self.queue is not None:
            self._final = self.state()  # what state() shows once stopped
            self.queue.close()
            self.queue = None
        self._file_lock.release()

    def pause(self) -> None:
        """No new chunk goes out until resume() (the chunk under way finishes)."""
        self._user_paused = True

    def resume(self) -> None:
        self._user_paused = False
        self._wake.set()

    def retry_now(self) -> None:
        """Failed episodes back to the queue, the backoff cut short, the token read again."""
        self._backoff.clear()
        with self._lock:
            self._blocked = ""
            self._rescan = True
        self._token.forget()  # read again
        if self.queue is not None:
            self.queue.retry_failed()
        self._wake.set()

    def rescan(self) -> None:
        """Look at the data root now (after a recording ends or an episode is trashed)."""
        self._rescan = True
        self._wake.set()

    def idle(self) -> bool:
        """Nothing left to do: every episode verified, failed, trashed or its deletion sent, or sent
        to a server that cannot confirm episodes (those stay `verifying`, their copies kept)."""
        if self.queue is None or self._rescan or self._scanning:
            return False
        counts = self.queue.counts()
        if any(counts[s] for s in (QUEUED, UPLOADING, DELETE_QUEUED)):
            return False
        return not counts[VERIFYING] or all(e.last_error == NOT_CONFIRMED for e in self.queue.entries(VERIFYING))

    def wait_idle(self, timeout: float | None = None) -> bool:
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self.idle():
            if self._thread is None or not self._thread.is_alive():
                return False
            if deadline is not None and time.monotonic() > deadline:
                return False
            time.sleep(0.05)
        return True

    def state(self) -> UploadState:
        queue = self.queue
        try:
            rows = queue.entries() if queue is not None else None
        except sqlite3.ProgrammingError:  # stop() closed it meanwhile
            rows = None
        if rows is None and self._final is not None:
            return replace(self._final, running=False, current="", rate_bps=0.0)
        rows = rows or []
        current, current_done, rate = self._progress.view()
        retry_in = self._backoff.wait_s()
        with self._lock:
            blocked, last_error, problems = self._blocked, self._last_error, self._problems
        return snapshot(self.root, rows, running=self._thread is not None and self._thread.is_alive(),
                        paused="paused" if self._user_paused else ("recording" if self._is_recording() else ""),
                        blocked=blocked, current=current, current_done=current_done, rate_bps=rate,
                        last_error=last_error, retry_in_s=retry_in, problems=problems)

    # -- the worker thread -------------------------------------------------------------------------

    def _make_client(self, token: str) -> TusClient:
        c = self.config
        limiter = TokenBucket(c.bandwidth_bytes_per_s) if c.bandwidth_bytes_per_s else None
        return TusClient(c.server_url, token, connect_timeout_s=c.connect_timeout_s, read_timeout_s=c.read_timeout_s,
                         chunk_bytes=c.chunk_bytes, limiter=limiter, ca_file=c.ca_file,
                         chunk_checksum=c.chunk_checksum)

    def _token_changed(self) -> bool:
        """Re-read the token when its file changed (or retry_now asked); True when a new one is in use."""
        try:
            token = self._token.read_if_changed()
        except TokenError as e:
            with self._lock:
                self._blocked = str(e)
            return False
        if token is None:
            return False
        self._client.token = token
        return True

    def _run(self) -> None:
        local.lower_priority()
        while not self._stop.is_set():
            try:
                wait = self._step()
            except Exception as e:  # a bug must not kill the uploader silently: say it, back off
                log.exception("uploader step failed")
                self._transient(None, f"internal error: {e}")
                wait = 1.0
            if wait:
                self._wake.wait(wait)
                self._wake.clear()
        self._client.close()

    def _step(self) -> float:
        """Do what is due; 0 when there may be more to do at once, else how long to wait."""
        now = time.monotonic()
        if self._rescan or now >= self._next_scan:
            self._scanning = True  # idle() must not read an empty queue before the first scan is in it
            self._rescan = False  # cleared before: a rescan() asked during this scan is not lost
            try:
                self._next_scan = now + self.config.scan_interval_s
                report = self.queue.scan()
                with self._lock:
                    self._problems = tuple(report.problems)
                local.remove_verified_copies(self.root, self.queue, self.config)
            finally:
                self._scanning = False
        if self._blocked:
            if not self._token_changed():
                return 1.0
            with self._lock:
                self._blocked = ""
            self.queue.retry_failed(only_error=TOKEN_REFUSED)
        if self._user_paused or self._is_recording():
            return 0.5
        if (wait := self._backoff.wait_s()) > 0:
            return min(wait, 1.0)
        if self._token_changed():
            log.info("token file changed; using the new token")
        if self._deletions() or self._poll_verifications():
            return 0.0
        entry = self.queue.next_upload(time.time())
        if entry is None:
            return self._time_to_next()
        self._send_episode(entry)
        return 0.0

    def _time_to_next(self) -> float:
        due = [r.next_attempt_unix for r in self.queue.entries(QUEUED, UPLOADING, VERIFYING, DELETE_QUEUED)]
        wait = min([max(0.0, t - time.time()) for t in due], default=self.config.scan_interval_s)
        return max(0.01, min(wait, max(0.0, self._next_scan - time.monotonic()), self.config.scan_interval_s))

    def _is_recording(self) -> bool:
        try:
            return bool(self._recording and self._recording())
        except Exception:  # a probe that fails must not stop uploads for good
            log.exception("recording probe failed")
            return False

    def _pause_now(self) -> bool:
        """Within a chunk, once a second: shutdown, pause or a recording ends it there."""
        return self._stop.is_set() or self._user_paused or self._is_recording()

    def _keep_going(self) -> bool:
        """Between two chunks: stop for shutdown, pause or a recording; answer due verifications."""
        if self._pause_now():
            return False
        self._poll_verifications()
        return True

    # -- errors ------------------------------------------------------------------------------------

    def _transient(self, entry: QueueEntry | None, message: str, retry_after_s: float | None = None) -> None:
        """Back off every request (uploader/backoff.py)."""
        delay = self._backoff.failed(retry_after_s)
        with self._lock:
            self._last_error = message
        if entry is not None:
            self.queue.failed_attempt(entry.episode_id, message, time.time() + delay)
        log.info("%s; next try in %.1f s", message, delay)

    def _handle(self, entry: QueueEntry, e: TusError) -> None:
        if self._stop.is_set():
            return  # our own abort() on shutdown, not the network
        if e.kind == AUTH:
            with self._lock:
                self._blocked = self._last_error = TOKEN_REFUSED
            self.queue.failed_attempt(entry.episode_id, TOKEN_REFUSED, state=FAILED)
        elif e.transient or e.kind == CHECKSUM:
            self._transient(entry, str(e), e.retry_after_s)
        else:
            self._fail(entry, str(e))

    def _fail(self, entry: QueueEntry, message: str) -> None:
        with self._lock:
            self._last_error = message
        self.queue.failed_attempt(entry.episode_id, message, state=FAILED)

    def _succeeded(self) -> None:
        self._backoff.succeeded()

    # -- one episode -------------------------------------------------------------------------------

    def _send_episode(self, entry: QueueEntry) -> None:
        try:
            mcap = entry.mcap_path(self.root)
            manifest_bytes = local.read_own_manifest(self.root, entry)
        except (OSError, UnsafeName, ManifestError) as e:
            self._rescan = True  # trashed or removed meanwhile? The scan will say
            self._fail(entry, f"cannot read the episode on this computer: {e}")
            return
        if not mcap.is_file() or mcap.stat().st_size != entry.bytes:
            size = mcap.stat().st_size if mcap.is_file() else None
            self._rescan = True
            self._fail(entry, "the episode file is gone from this computer" if size is None else
                       f"the episode file is {size} bytes, its manifest says {entry.bytes} (damaged?)")
            return
        self.queue.update(entry.episode_id, state=UPLOADING, next_attempt_unix=0)
        base = {"episode_id": entry.episode_id, "collector": entry.collector, "location": entry.location,
                "task": entry.task}
        self._progress.begin(entry.episode_id, entry.bytes_confirmed)
        try:
            meta = base | {"role": "manifest", "sha256": hashlib.sha256(manifest_bytes).hexdigest(),
                           "filename": entry.manifest_name}
            word = self._send_file(entry, "manifest_url", Source(data=manifest_bytes), len(manifest_bytes), meta, 0)
            if word is None or word.state != "stored":
                meta = base | {"role": "mcap", "sha256": entry.sha256, "filename": entry.mcap_name}
                with Source(path=mcap) as src:
                    word = self._send_file(entry, "mcap_url", src, entry.bytes, meta, len(manifest_bytes))
            self.queue.update(entry.episode_id, state=VERIFYING, next_attempt_unix=0, last_error="",
                              bytes_confirmed=entry.bytes + len(manifest_bytes))
            self._succeeded()
            if word is not None and word.state == "stored" and word.sha256:
                self._judge(entry, {"state": "stored", "sha256": word.sha256})  # verified in the answer itself
        except Interrupted:
            pass  # paused or stopping: the queue keeps the URLs, the server the offsets
        except TusError as e:
            self._handle(entry, e)
        finally:
            self._progress.end()

    def _send_file(self, entry: QueueEntry, url_field: str, source: Source, length: int, meta: dict[str, str],
                   before: int) -> EpisodeWord | None:
        """Create (or resume) one upload and send it whole; the server's word on the episode: `stored`
        (without a sha256) when it stores it already and nothing was sent."""
        url = getattr(self.queue.get(entry.episode_id), url_field)

        def sent(position: int) -> None:  # within a chunk: for the bar and the rate, not the queue
            self._progress.sent(before + position)

        def progress(offset: int) -> None:  # confirmed by the server: the queue too
            sent(offset)
            self.queue.update(entry.episode_id, bytes_confirmed=before + offset)

        for _ in range(3):
            new = url is None or not self._client.owns(url)  # a changed server_url: old URLs are not its
            if new:
                # A small file in memory (the manifest) goes with the POST where the server takes it.
                created = self._client.create(length, meta, source if source.data is not None else None)
                if created.already_stored:
                    return EpisodeWord("stored")
                url = created.url
                # Durable before the rest goes (a kill just before, after a POST with a body, leaves
                # the server an upload nobody resumes: it expires there).
                self.queue.update(entry.episode_id, **{url_field: url})
                if created.offset:
                    progress(created.offset)
                if created.offset == length:
                    return created.word
                new = created.offset == 0  # a body cut short: the server says how much it kept
            try:
                return self._client.upload(url, source, length, progress, self._keep_going, self._pause_now, sent,
                                           new=new)
            except TusError as e:
                if e.kind != GONE:
                    raise
                self.queue.update(entry.episode_id, **{url_field: None})  # expired there: a new one
                url = None
        raise TusError("the server keeps losing the upload (gone three times)", SERVER)

    # -- verification and deletion -----------------------------------------------------------------

    def _poll_verifications(self) -> bool:
        """Ask the server about every sent episode due for a check; True when one was asked."""
        asked = False
        for entry in self.queue.entries(VERIFYING):
            if entry.next_attempt_unix > time.time():
                continue
            asked = True
            try:
                if self._client.confirms_episodes is None:
                    self._client.options()  # whether "not known" can mean "never will be"
                reply = self._client.episode(entry.episode_id)
            except TusError as e:
                self._handle(entry, e)
                return asked
            self._succeeded()
            self._judge(entry, reply)
        return asked

    def _judge(self, entry: QueueEntry, reply: dict | None) -> None:
        state = reply.get("state") if reply else None
        eid = entry.episode_id
        if state == "stored":
            if reply.get("sha256") not in (None, entry.sha256):
                self._fail(entry, f"the server stores another file under {eid} (sha256 {str(reply['sha256'])[:12]}...)")
            else:
                self.queue.update(eid, state=VERIFIED, verified_unix=time.time(), last_error="", next_attempt_unix=0)
            return
        if state == "rejected":
            reason = f"server rejected the episode: {reply.get('reason') or 'no reason given'}"
            try:
                damaged = sha256_file(entry.mcap_path(self.root)) != entry.sha256
            except (OSError, UnsafeName):
                damaged = False
            if damaged:
                self._fail(entry, "the file on this computer does not match its manifest's sha256 (damaged on "
                                  "disk?); not sending it again")
            elif entry.rejections + 1 >= self.config.max_rejections:
                self._fail(entry, f"{reason} ({entry.rejections + 1} times)")
            else:
                self.queue.restart_from_zero(eid, reason)
            return
        if state is None and self._client is not None and self._client.confirms_episodes is False:
            # A plain tus server (tusd): sent, but nobody can say it was verified. Kept here; asked
            # again now and then in case the server is swapped for ours.
            self.queue.update(eid, next_attempt_unix=time.time() + NOT_CONFIRMED_RETRY_S, last_error=NOT_CONFIRMED)
            return
        # pending, or not known yet: ask again later
        wait = self.config.poll_interval_s * (1 if state == "pending" else 5)
        self.queue.update(eid, next_attempt_unix=time.time() + wait,
                          last_error="" if state == "pending" else "the server does not know this episode (yet)")

    def _deletions(self) -> bool:
        did = False
        for entry in self.queue.entries(DELETE_QUEUED):
            if entry.next_attempt_unix > time.time():
                continue
            did = True
            try:
                for url in (entry.manifest_url, entry.mcap_url):
                    if url and self._client.owns(url):
                        self._client.terminate(url)
                self._client.delete_episode(entry.episode_id)
            except TusError as e:
                if e.kind == AUTH:  # blocked as for uploads, but the row stays a deletion to send
                    with self._lock:
                        self._blocked = self._last_error = TOKEN_REFUSED
                    self.queue.failed_attempt(entry.episode_id, TOKEN_REFUSED)
                    return did
                if e.transient:
                    self._handle(entry, e)
                    return did
                self.queue.failed_attempt(entry.episode_id, str(e), time.time() + self.config.backoff_max_s)
                continue
            self._succeeded()
            self.queue.update(entry.episode_id, state=DELETED_SENT, manifest_url=None, mcap_url=None, last_error="")
        return did
