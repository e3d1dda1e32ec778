"""The control socket's commands for a collector window in another process (recorder/remote.py is
that window's side): what the recorder is (`info`), its status with the trigger actions queued for
the window (`gui_poll`; `asking`: true/false when the window opened/closed its delete question, so that the
pedal answers it), a trigger key pressed in the window (`key`), the newest camera frames
(`latest`), the live cube check (`tracking`) and the uploader's Retry now (`upload_retry`; the
uploader's state rides on every `gui_poll` as `upload`, null when none is configured). A reply is
one JSON line like every other; a 720p JPEG in base64 makes it ~200 KB, which the socket and
`send_command` carry whole.
"""
from __future__ import annotations

import base64
import os
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

from contract.samples import JpegImage
from recorder.messages import CommandRefused, RecorderInfo
from recorder.recorder import Recorder


def latest_jpegs(recorder: Recorder, topics: list[str], since: dict[str, int] | None = None) -> dict[str, tuple[int, bytes]]:
    """Per image topic asked for: (log_time_ns, JPEG) of its newest frame, if newer than `since`
    gives; topics the recorder does not have, or that are not images, are left out."""
    since = since or {}
    out = {}
    for topic in topics:
        item = recorder.latest(str(topic))
        if item is not None and isinstance(item.payload, JpegImage) and item.log_time_ns > int(since.get(topic, -1)):
            out[topic] = (item.log_time_ns, item.payload.data)
    return out


def recorder_info(recorder: Recorder, palm_rotations: dict[str, int] | None = None,
                  trigger_keys: dict[str, str] | None = None, output: str = "") -> RecorderInfo:
    """What a window needs of this recorder to lay itself out (`palm_rotations`, `trigger_keys`:
    from the rig or the replayed episode, which the recorder itself does not know; `output`: where
    its output can be read)."""
    s = recorder.settings
    return RecorderInfo(
        rig_id=s.rig_id, session=recorder.session, pid=os.getpid(), data_root=str(s.data_root), sides=tuple(s.sides),
        devices=tuple(d.name for d in recorder.devices),
        image_topics=tuple(t.topic for d in recorder.devices for t in d.topics() if t.payload_type is JpegImage),
        has_tracking=recorder.tracking is not None, min_free_gb_to_start=s.min_free_gb_to_start,
        palm_rotations=dict(palm_rotations or {}), trigger_keys=dict(trigger_keys or {}), output=output,
    )


@dataclass
class WindowLink:
    """What the socket offers a window in another process: `on_key` presses a trigger key (the
    recorder's TriggerMap.press), `on_poll` marks the window attached and returns the actions
    queued for it (TriggerDispatch.window_polled; called with `asking=` when the window opened or closed
    its delete question); `palm_rotations`, `trigger_keys` and `output`
    go into `info`. `upload` returns the uploader's state as a plain dict (recorder.messages.UploadView;
    it must not block: the recorder process keeps it ready) and `on_upload_retry` is its Retry
    now; both None when no uploader is configured (the recorder may not import uploader/)."""

    on_key: Callable[[str], str | None] | None = None
    on_poll: Callable[[], list[str]] | None = None
    palm_rotations: dict[str, int] = field(default_factory=dict)
    trigger_keys: dict[str, str] = field(default_factory=dict)
    output: str = ""  # where the recorder's output can be read (a log file, the journal)
    upload: Callable[[], dict[str, Any] | None] | None = None
    on_upload_retry: Callable[[], None] | None = None


def window_answer(recorder: Recorder, link: WindowLink, cmd: str, req: dict[str, Any]) -> dict[str, Any]:
    """The replies to the window's commands (info, gui_poll, key, latest, tracking, upload_retry)."""
    if cmd == "info":
        info = recorder_info(recorder, link.palm_rotations, link.trigger_keys, link.output)
        return {"ok": True, "result": info.to_dict()}
    if cmd == "gui_poll":
        asking = req.get("asking")  # the window opened/closed its delete question (TriggerDispatch)
        if asking is not None and not isinstance(asking, bool):
            raise TypeError("asking must be true, false or absent")
        pending = (link.on_poll() if asking is None else link.on_poll(asking=asking)) if link.on_poll is not None else []
        return {"ok": True, "result": None, "pending": pending, "session": recorder.session,
                "status": recorder.status().to_dict(), "upload": _upload(link)}
    if cmd == "upload_retry":
        if link.on_upload_retry is None:
            raise CommandRefused(NO_UPLOADER)
        link.on_upload_retry()
        return {"ok": True, "result": None, "upload": _upload(link)}
    if cmd == "key":
        if link.on_key is None:
            raise CommandRefused("this recorder takes no trigger keys")
        return {"ok": True, "result": link.on_key(str(req["key"])), "status": recorder.status().to_dict()}
    if cmd == "latest":
        topics, since = req.get("topics", []), req.get("since") or {}
        if not isinstance(topics, list) or not isinstance(since, dict) or not all(
                isinstance(v, int) for v in since.values()):
            raise TypeError("topics must be a list, since an object of integer log times")
        images = latest_jpegs(recorder, [str(t) for t in topics], since)
        return {"ok": True, "result": {t: {"log_time_ns": ns, "jpeg": base64.b64encode(data).decode("ascii")}
                                       for t, (ns, data) in images.items()}}
    assert cmd == "tracking"
    state = recorder.tracking.state() if recorder.tracking is not None else None
    return {"ok": True, "result": None if state is None else asdict(state)}


def _upload(link: WindowLink) -> dict[str, Any] | None:
    return link.upload() if link.upload is not None else None


NO_UPLOADER = "no uploader is configured for this rig: add an upload: section to the rig config (docs/UPLOAD.md)"
WINDOW_COMMANDS = ("info", "gui_poll", "key", "latest", "tracking", "upload_retry")
