"""The collector window's view of a recorder: what it reads and what it asks for.

In the field the recorder runs in its own process and the window talks to it over the control
socket (`RemoteClient`, recorder/remote.py), so a window that crashes or is closed leaves the
recording going. Tests and benchmarks drive an in-process recorder (`LocalClient`), on a virtual
clock where they need exact time. The window uses only this interface, so both are the same to it.

Which calls may block says which thread makes them: `status`, `problem`, `attach_count` and
`take_pending` and `upload_state` never block (the GUI thread calls them at every redraw); the others may wait for
the recorder's writer or a socket and are called from the window's worker threads only.
"""
from __future__ import annotations

from typing import Any, Callable, Protocol

from recorder.control import perform
from recorder.messages import CommandRefused, RecorderInfo, RecorderStatus, UploadView
from recorder.recorder import Recorder
from recorder.tracking_monitor import TrackingState
from recorder.trigger_dispatch import TriggerDispatch
from recorder.triggers import TriggerMap
from recorder.window_commands import NO_UPLOADER, latest_jpegs, recorder_info


class RecorderClient(Protocol):
    @property
    def info(self) -> RecorderInfo: ...

    def status(self) -> RecorderStatus:
        """The newest status snapshot (never blocks)."""

    def problem(self) -> str:
        """"" while the recorder answers; else what the window should say (never blocks)."""

    def attach_count(self) -> int:
        """How often the client has (re)attached: a change means a recorder (perhaps a restarted
        one) to take the state of (never blocks)."""

    def take_pending(self) -> list[str]:
        """Trigger actions the recorder left for the window (delete_last, quit); never blocks."""

    def set_asking(self, asking: bool) -> None:
        """The window opened (True) or closed (False) its delete question: while it is open, every
        trigger action is handed to the window as its answer (TriggerDispatch); never blocks."""

    def upload_state(self) -> UploadView | None:
        """The recorder process's uploader, None when none is configured (never blocks)."""

    def perform(self, action: str, args: dict[str, Any] | None = None) -> Any:
        """Carry out a command (recorder/control.py's `perform`, and `upload_retry`: the uploader's
        Retry now); CommandRefused with the reason."""

    def press(self, key: str) -> str | None:
        """A trigger key pressed in the window: the recorder's debounced TriggerMap.press."""

    def latest_jpegs(self, topics: list[str], since: dict[str, int]) -> dict[str, tuple[int, bytes]]:
        """Per image topic, (log_time_ns, JPEG) of its newest frame if newer than `since` says."""

    def tracking_state(self) -> TrackingState | None: ...

    def close(self) -> None: ...


class LocalClient:
    """A recorder in this process, with the window's trigger keys debounced on the recorder's clock
    and dispatched as the recorder process does it (start/stop at once; delete_last and quit to
    the window, which is always attached here). `upload` and `upload_retry`: an uploader in this
    process, as the recorder process offers its own (recorder/window_commands.py WindowLink)."""

    def __init__(self, recorder: Recorder, trigger_keys: dict[str, str], debounce_s: float,
                 palm_rotations: dict[str, int] | None = None, *,
                 upload: Callable[[], dict[str, Any] | None] | None = None,
                 upload_retry: Callable[[], None] | None = None) -> None:
        self.recorder = recorder
        self._upload = upload
        self._upload_retry = upload_retry
        self._palm = dict(palm_rotations or {})
        self._keys = dict(trigger_keys)
        self.dispatch = TriggerDispatch(lambda action: perform(recorder, action), lambda: None, attached_s=None)
        self.triggers = TriggerMap(trigger_keys, debounce_s, self.dispatch.dispatch, recorder.clock.mono_ns)

    @property
    def info(self) -> RecorderInfo:  # read live: tests change the recorder's settings under a window
        return recorder_info(self.recorder, self._palm, self._keys)

    def status(self) -> RecorderStatus:
        return self.recorder.status()

    def problem(self) -> str:
        return ""

    def attach_count(self) -> int:
        return 1

    def take_pending(self) -> list[str]:
        return self.dispatch.window_polled()

    def set_asking(self, asking: bool) -> None:
        self.dispatch.window_polled(asking=asking)

    def upload_state(self) -> UploadView | None:
        data = self._upload() if self._upload is not None else None
        return None if data is None else UploadView.from_dict(data)

    def perform(self, action: str, args: dict[str, Any] | None = None) -> Any:
        if action == "upload_retry":
            if self._upload_retry is None:
                raise CommandRefused(NO_UPLOADER)
            self._upload_retry()
            return None
        return perform(self.recorder, action, args)

    def press(self, key: str) -> str | None:
        return self.triggers.press(key)

    def latest_jpegs(self, topics: list[str], since: dict[str, int]) -> dict[str, tuple[int, bytes]]:
        return latest_jpegs(self.recorder, topics, since)

    def tracking_state(self) -> TrackingState | None:
        return self.recorder.tracking.state() if self.recorder.tracking is not None else None

    def close(self) -> None:
        pass  # the recorder belongs to whoever made it
