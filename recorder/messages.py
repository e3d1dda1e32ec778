"""What the recorder is told and tells: its settings, the status snapshot the GUI and the control
socket read, the summary of a finished episode, the errors of commands and of start-up, and the
uploader's state as the window shows it (UploadView: the uploader runs in the recorder process).

Plain data with no threads, so the GUI (ui/) and the socket can import it without the recorder.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from contract.health import DeviceHealth
from contract.quality import QualityThresholds, Verdict
from devices.clock import Clock
from recorder.disk import DataRootError, check_data_root
from contract.manifest import DEFAULT_FILE_MODE, Manifest
from contract.metadata import EpisodeMeta
from contract.writer import EpisodeFileWriter
from recorder.lock import DataRootBusy, DataRootLock
from recorder.store import PARTIAL_SUFFIX, EpisodeStore
from recorder.tracking_monitor import TrackingState

SOFTWARE = "dexwild 0.1.0"


def session_name(rig_id: str) -> str:
    """`<rig id>-<UTC now>`: with the rig id, unique across rigs and time."""
    return f"{rig_id}-{datetime.now(timezone.utc).strftime('%Y%m%dT%H%M%SZ')}"


class CommandRefused(RuntimeError):
    """A command cannot be carried out now; str() is the reason, for the collector to read."""


class CannotStart(RuntimeError):
    """The recorder cannot start (data root unusable, another recorder running); one line, and no
    device was started. `busy`: another process holds the data root (try again once it is closed)."""

    def __init__(self, message: str, busy: bool = False) -> None:
        super().__init__(message)
        self.busy = busy


@dataclass(kw_only=True)
class RecorderSettings:
    data_root: Path
    rig_id: str
    embodiment: str  # human | robot
    sides: tuple[str, ...]
    collector: str
    location: str
    task: str
    episodes_target: int = 100
    min_free_gb_to_start: float = 2.0
    min_free_gb_while_recording: float = 1.0
    queue_seconds: float = 2.0
    chunk_seconds: float = 0.25
    fsync_seconds: float = 0.5
    compression: str = "none"
    create_data_root: bool = False  # else the data root's parent must exist (an unmounted disk is an error)
    file_mode: int = DEFAULT_FILE_MODE  # episode files and manifests
    device_info: dict[str, dict[str, Any]] = field(default_factory=dict)  # name -> kind, side, fps, ...
    quality: QualityThresholds = field(default_factory=QualityThresholds)  # the server's filter, forecast

    def open_episode(self, store: EpisodeStore, session: str, seq: int, clock: Clock, start_ns: int,
                     found: dict[str, dict[str, Any]] | None = None) -> EpisodeFileWriter:
        """Create `<session>/<id>.mcap.partial` with its episode record. `found`: per device, what it
        reported at run time (Device.describe), added to its entry in the metadata."""
        episode_id = f"{session}-{seq:03d}"
        devices = {name: {**info, **(found or {}).get(name, {})} for name, info in self.device_info.items()}
        meta = EpisodeMeta(
            episode_id=episode_id, embodiment=self.embodiment, sides=tuple(self.sides), task=self.task,
            collector=self.collector, location=self.location, rig_id=self.rig_id, session=session,
            software=SOFTWARE, clock_offset_ns=clock.offset_ns, start_unix_ns=start_ns, devices=devices,
        )
        partial = store.session_dir(session) / (episode_id + PARTIAL_SUFFIX)
        return EpisodeFileWriter(partial, meta, self.compression, self.chunk_seconds, self.fsync_seconds, mode=self.file_mode)


def claim_data_root(lock: DataRootLock, settings: RecorderSettings, session: str) -> None:
    """Check the data root (creating it where allowed) and take its lock; CannotStart otherwise."""
    try:
        check_data_root(settings.data_root, settings.create_data_root)
        lock.acquire(session)
    except DataRootBusy as e:
        raise CannotStart(str(e), busy=True) from None
    except DataRootError as e:
        raise CannotStart(str(e)) from None
    except OSError as e:
        raise CannotStart(f"data root {settings.data_root}: cannot lock it ({e.strerror or e})") from None


@dataclass(frozen=True)
class EpisodeSummary:
    episode_id: str
    file: str
    duration_s: float
    status: str
    drops: int
    stop_reason: str = ""
    tracked_share: dict[str, float | None] = field(default_factory=dict)  # live check, per side
    # The shared verdict (contract/quality.py) on the recorder's estimates: a forecast of the server's.
    verdict: Verdict | None = None

    @classmethod
    def of_manifest(cls, m: Manifest, verdict: Verdict) -> EpisodeSummary:
        """An episode on disk (a restart, the one before a deleted one), as the card shows it."""
        return cls(m.episode_id, m.file, m.duration_s, m.status, m.drops, m.stop_reason,
                   dict(verdict.tracked_share), verdict)


@dataclass(frozen=True)
class RecorderStatus:
    state: str  # idle | recording
    episode_id: str | None
    elapsed_s: float
    collector: str
    location: str
    task: str
    count_at_location: int  # episodes here not in the trash
    episodes_target: int
    free_gb: float
    devices: list[DeviceHealth]
    last_episode: EpisodeSummary | None
    message: str  # the latest refusal or error, in plain words ("" when none)
    recovered: list[str]
    tracking: TrackingState | None  # None on rigs without a tracking camera
    deletable: str | None = None  # the episode "delete last" would move to the trash
    passed_at_location: int = 0  # of count_at_location, those the verdict keeps (the window's counter)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RecorderStatus:
        """The inverse of to_dict (after a JSON round trip: lists for tuples, string keys); keys a newer
        recorder added are ignored. ValueError in one line when the data is not a status."""
        try:
            d = _known(cls, data)
            d["devices"] = [DeviceHealth(**_known(DeviceHealth, h)) for h in d["devices"]]
            if d.get("last_episode") is not None:
                last = _known(EpisodeSummary, d["last_episode"])
                if last.get("verdict") is not None:
                    last["verdict"] = Verdict.from_dict(last["verdict"])
                d["last_episode"] = EpisodeSummary(**last)
            if d.get("tracking") is not None:
                d["tracking"] = tracking_from_dict(d["tracking"])
            d["recovered"] = list(d["recovered"])
            return cls(**d)
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise ValueError(f"not a recorder status ({type(e).__name__}: {e})") from None


def _known(cls: type, data: dict[str, Any]) -> dict[str, Any]:
    """The entries of `data` that are fields of the dataclass `cls`."""
    names = {f.name for f in fields(cls)}
    return {k: v for k, v in dict(data).items() if k in names}


def tracking_from_dict(data: dict[str, Any]) -> TrackingState:
    """TrackingState from its asdict() after JSON: marker tuples and integer marker ids restored."""
    d = _known(TrackingState, data)
    d["markers"] = {side: tuple(int(i) for i in ids) for side, ids in d["markers"].items()}
    for key in ("corners", "corners_right"):  # JSON object keys are strings
        d[key] = {int(k): [list(map(float, c)) for c in v] for k, v in d.get(key, {}).items()}
    return TrackingState(**d)


@dataclass(frozen=True)
class RecorderInfo:
    """What a window needs to lay itself out for a recorder; fixed for the recorder's life (the
    control socket's `info`)."""

    rig_id: str
    session: str
    pid: int
    data_root: str
    sides: tuple[str, ...]
    devices: tuple[str, ...]  # device names, in the recorder's order (the window's tiles)
    image_topics: tuple[str, ...]  # what `latest` can send
    has_tracking: bool
    min_free_gb_to_start: float
    palm_rotations: dict[str, int] = field(default_factory=dict)  # palm image topic -> mounting rotation
    trigger_keys: dict[str, str] = field(default_factory=dict)  # key name -> action, as the recorder maps them
    output: str = ""  # where the recorder's output can be read: its log file, the journal ("" unknown)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RecorderInfo:
        try:
            d = _known(cls, data)
            for k in ("sides", "devices", "image_topics"):
                d[k] = tuple(d[k])
            d["palm_rotations"] = {str(t): int(r) for t, r in d.get("palm_rotations", {}).items()}
            d["trigger_keys"] = {str(k): str(a) for k, a in d.get("trigger_keys", {}).items()}
            d["output"] = str(d.get("output", ""))
            return cls(**d)
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise ValueError(f"not a recorder's info ({type(e).__name__}: {e})") from None


UPLOAD_PHASES = ("queued", "uploading", "unconfirmed", "done", "failed", "elsewhere")


@dataclass(frozen=True)
class UploadView:
    """The recorder process's uploader as the window shows it (`gui_poll`'s `upload`; app/recorder_upload.py
    makes it). Plain data, so the window needs no uploader/ code. `phase`: queued (waiting its turn or
    paused while recording), uploading, unconfirmed (all sent, but to a server that cannot confirm
    episodes, e.g. tusd: the copies stay), done (nothing left to send), failed (`error` says why in
    plain words; Retry now helps), elsewhere (another uploader on this computer has the data root)."""

    phase: str
    error: str = ""  # plain words ("no network (...)", "server refused the token"); "" when none
    paused: str = ""  # "" or why no chunk goes out: "recording", "paused"
    queued: int = 0
    uploading: int = 0  # sending, or sent and waiting for the server's verification
    unconfirmed: int = 0  # of those, sent to a server that cannot confirm episodes
    done: int = 0  # verified by the server
    failed: int = 0  # need Retry now (or a person)
    batch_episodes: int = 0  # episodes of the current batch (those pending since the queue was last empty)
    batch_done: int = 0  # of them, verified
    bytes_total: int = 0  # of the current batch
    bytes_done: int = 0
    rate_bps: float = 0.0  # bytes per second while sending
    retry_in_s: float = 0.0  # a backoff under way: seconds until the next try

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> UploadView:
        """Keys a newer recorder added are ignored; ValueError in one line when it is not an upload view."""
        try:
            d = _known(cls, data)
            for f in fields(cls):
                if f.name not in d:
                    continue
                kind = {"int": int, "float": float, "str": str}[str(f.type)]
                value = d[f.name]
                if isinstance(value, bool) or not isinstance(value, (int, float) if kind is float else kind):
                    raise TypeError(f"{f.name} is {value!r}, not {kind.__name__}")
                d[f.name] = kind(value)
            if d.get("phase") not in UPLOAD_PHASES:
                raise ValueError(f"phase {d.get('phase')!r} is not one of {', '.join(UPLOAD_PHASES)}")
            return cls(**d)
        except (TypeError, ValueError, AttributeError) as e:
            raise ValueError(f"not an upload state ({type(e).__name__}: {e})") from None
