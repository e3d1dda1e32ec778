"""A recorder in another process, seen through its control socket: the collector window's
RecorderClient in the field (recorder/client.py has the interface).

A thread of its own polls the recorder (`gui_poll`, 10 times a second): the status snapshot the
window redraws from, the trigger actions left for the window and the uploader's state (which
the recorder process runs). So the GUI thread never waits
for the socket, and the recorder knows a window is attached. When the recorder stops answering,
`problem()` says so (and where its log is) and the poll goes on, slower: a recorder that comes
back (restarted by systemd, or by hand) is attached again by itself, and `attach_count()` tells
the window to take its state.
"""
from __future__ import annotations

import base64
import binascii
import logging
import threading
import time
from pathlib import Path
from typing import Any

from recorder.control import ControlError, send_command
from recorder.messages import CommandRefused, RecorderInfo, RecorderStatus, UploadView, tracking_from_dict
from recorder.tracking_monitor import TrackingState

log = logging.getLogger(__name__)
POLL_S = 0.1  # the window redraws at 10 Hz
GONE_POLL_S = 0.5  # how often a recorder that stopped answering is looked for again
POLL_TIMEOUT_S = 3.0  # a poll waits this long for the reply (the recorder answers in ~1 ms)
COMMAND_TIMEOUT_S = 15.0  # a stop waits for the writer to finish the file
BUSY_RETRY_S = 1.0  # a recorder whose connection slots are all busy is retried this long


class RemoteClient:
    """`path`: the recorder's control socket; `log_file`: where its output goes, named when it
    stops (unless the recorder said where in its `info`)."""

    def __init__(self, path: Path, log_file: Path | None = None, *, poll_s: float = POLL_S,
                 poll_timeout_s: float = POLL_TIMEOUT_S) -> None:
        self.path = Path(path)
        self.log_file = log_file
        self._poll_s = poll_s
        self._timeout = poll_timeout_s
        self._lock = threading.Lock()
        self._info: RecorderInfo | None = None
        self._status: RecorderStatus | None = None
        self._status_sent = 0  # when the request behind _status was sent (an older reply never wins)
        self._pending: list[str] = []
        self._asking: bool | None = None  # the window's question opened/closed, for the next poll to say
        self._upload: UploadView | None = None
        self._upload_problem = ""
        self._problem = ""
        self._attaches = 0
        self._stop = threading.Event()
        self._wake = threading.Event()  # poll now (the window's question closed: the pedal is free again)
        self._thread: threading.Thread | None = None

    # ---- attaching ---------------------------------------------------------------------------
    def connect(self) -> RecorderInfo:
        """Attach to the recorder (ControlError when none answers), then poll it in the background."""
        self._attach()
        self._thread = threading.Thread(target=self._run, name="gui-poll", daemon=True)
        self._thread.start()
        return self.info

    def _attach(self) -> None:
        info = RecorderInfo.from_dict(self._send("info", self._timeout)["result"])
        reply = self._send("gui_poll", self._timeout)
        with self._lock:
            self._info = info
            self._problem = ""
            self._attaches += 1
        self._take_poll(reply)

    def _send(self, cmd: str, timeout: float, **args: Any) -> dict[str, Any]:
        """One command; ControlError when the recorder cannot be reached, CommandRefused when it
        answers with an error (the reply's status, if any, is taken in first)."""
        sent = time.monotonic_ns()
        reply = send_command(self.path, cmd, timeout, retry_s=BUSY_RETRY_S, **args)
        if isinstance(reply.get("status"), dict):
            self._set_status(reply["status"], sent)
        if not reply.get("ok"):
            raise CommandRefused(str(reply.get("error", "refused")))
        return reply

    def _set_status(self, data: dict[str, Any], sent: int) -> None:
        status = RecorderStatus.from_dict(data)
        with self._lock:
            if sent >= self._status_sent:
                self._status, self._status_sent = status, sent

    def _take_poll(self, reply: dict[str, Any]) -> None:
        """Pending actions from a poll; a different session means another recorder answers now
        (restarted between two polls): attached anew."""
        if self._info is not None and reply.get("session", self._info.session) != self._info.session:
            self._attach()
            return
        pending = [str(a) for a in reply.get("pending", [])]
        upload = self._upload
        try:
            upload = None if reply.get("upload") is None else UploadView.from_dict(reply["upload"])
        except ValueError as e:  # the recorder still answers: keep the last good view, say it once in the log
            if str(e) != self._upload_problem:
                log.warning("gui_poll: %s", e)
            self._upload_problem = str(e)
        with self._lock:
            self._pending.extend(pending)
            self._upload = upload

    def _run(self) -> None:
        while True:
            self._wake.wait(GONE_POLL_S if self._problem else self._poll_s)
            self._wake.clear()
            if self._stop.is_set():
                return
            try:
                if self._problem:
                    self._attach()  # back again, perhaps a new process: its info anew
                else:
                    with self._lock:
                        asking, self._asking = self._asking, None
                    try:
                        args = {} if asking is None else {"asking": asking}
                        self._take_poll(self._send("gui_poll", self._timeout, **args))
                    except (ControlError, CommandRefused, ValueError):
                        with self._lock:  # not delivered: said again by the next poll
                            self._asking = asking if self._asking is None else self._asking
                        raise
            except (ControlError, CommandRefused, ValueError) as e:
                self._gone(e)

    def _gone(self, error: Exception) -> str:
        log = (self._info.output if self._info else "") or (str(self.log_file) if self.log_file else "")
        why = "does not answer" if "did not answer" in str(error) else "stopped"
        text = (f"the recorder {why} ({error}); see {log}" if log else f"the recorder {why} ({error})") + \
            ". This window reconnects when it runs again"
        with self._lock:
            self._problem = text
        return text

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(self._timeout + 1.0)

    # ---- the window's reads (never block) ----------------------------------------------------
    @property
    def info(self) -> RecorderInfo:
        if self._info is None:
            raise RuntimeError("not attached: call connect() first")
        return self._info

    def status(self) -> RecorderStatus:
        with self._lock:
            if self._status is None:
                raise RuntimeError("not attached: call connect() first")
            return self._status

    def problem(self) -> str:
        with self._lock:
            return self._problem

    def attach_count(self) -> int:
        with self._lock:
            return self._attaches

    def take_pending(self) -> list[str]:
        with self._lock:
            out, self._pending = self._pending, []
        return out

    def set_asking(self, asking: bool) -> None:
        with self._lock:
            self._asking = asking
        self._wake.set()  # the poll thread tells the recorder at once

    def upload_state(self) -> UploadView | None:
        with self._lock:
            return self._upload

    # ---- calls that wait for the recorder (worker threads) ----------------------------------
    def perform(self, action: str, args: dict[str, Any] | None = None) -> Any:
        try:
            return self._send(action, COMMAND_TIMEOUT_S, **(args or {}))["result"]
        except ControlError as e:
            raise CommandRefused(self._gone(e)) from None

    def press(self, key: str) -> str | None:
        try:
            return self._send("key", self._timeout, key=key)["result"]
        except ControlError as e:
            raise CommandRefused(self._gone(e)) from None

    def latest_jpegs(self, topics: list[str], since: dict[str, int]) -> dict[str, tuple[int, bytes]]:
        """{} when the recorder cannot be reached (the poll reports that) or sends a bad frame."""
        try:
            result = self._send("latest", self._timeout, topics=list(topics), since=dict(since))["result"]
            return {str(t): (int(v["log_time_ns"]), base64.b64decode(v["jpeg"], validate=True)) for t, v in result.items()}
        except (ControlError, CommandRefused, KeyError, TypeError, ValueError, AttributeError, binascii.Error):
            return {}

    def tracking_state(self) -> TrackingState | None:
        try:
            result = self._send("tracking", self._timeout)["result"]
            return None if result is None else tracking_from_dict(result)
        except (ControlError, CommandRefused, KeyError, TypeError, ValueError, AttributeError):
            return None
