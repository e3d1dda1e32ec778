"""Builds the recorder and its devices from a rig config (the one place that knows both)."""
from __future__ import annotations

from dataclasses import asdict, replace
from pathlib import Path
from typing import Callable

from app.config import RigConfig
from contract.manifest import Manifest
from devices.base import Device
from devices.clock import Clock, VirtualClock
from devices.registry import DeviceContext, make_device
from devices.replay import Replay, ReplayError, load_replay
from devices.sim import SimWorld
from recorder.messages import RecorderSettings
from recorder.recorder import Recorder
from recorder.timed import LEAD_S, record_episodes

_INFO_FIELDS = ("kind", "side", "role", "fps", "latency_ms", "rotation", "resolution", "simulated", "hand", "serial",
                "driver")


def device_info(rig: RigConfig) -> dict[str, dict]:
    """What the episode metadata says of each device (enough to interpret its streams later)."""
    out = {}
    for d in rig.devices:
        fields = asdict(d)
        out[d.name] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in fields.items() if k in _INFO_FIELDS}
        if d.simulated:  # a simulated twin has no real driver
            out[d.name].pop("driver", None)
        if getattr(d, "intrinsics", None) is not None:
            out[d.name]["intrinsics"] = asdict(d.intrinsics)
        if getattr(d, "stereo", None) is not None:  # the calibration itself travels on its topics
            out[d.name]["stereo"] = d.stereo.layout
    return out


def build_devices(rig: RigConfig, clock: Clock) -> list[Device]:
    """The rig's devices, pacing and stamping on `clock` (the recorder's)."""
    world = SimWorld(rig.simulation, list(rig.sides)) if any(cfg.simulated for cfg in rig.devices) else None
    ctx = DeviceContext(clock=clock, sides=tuple(rig.sides), world=world, epoch_mono_ns=clock.mono_ns())
    return [make_device(cfg, ctx) for cfg in rig.devices]


def recorder_settings(rig: RigConfig) -> RecorderSettings:
    return RecorderSettings(
        data_root=rig.data_root,
        rig_id=rig.rig.id,
        embodiment=rig.rig.embodiment,
        sides=tuple(rig.sides),
        collector=rig.session.collectors[0],
        location=rig.session.locations[0],
        task=rig.session.tasks[0],
        episodes_target=rig.episodes_target_per_location,
        min_free_gb_to_start=rig.disk.min_free_gb_to_start,
        min_free_gb_while_recording=rig.disk.min_free_gb_while_recording,
        queue_seconds=rig.recorder.queue_seconds,
        chunk_seconds=rig.recorder.chunk_seconds,
        fsync_seconds=rig.recorder.fsync_seconds,
        compression=rig.recorder.compression,
        create_data_root=rig.create_data_root,
        file_mode=rig.recorder.file_mode_bits,
        device_info=device_info(rig),
    )


def build_recorder(rig: RigConfig, clock: Clock | None = None) -> Recorder:
    """The recorder and its devices on one clock (live unless given, e.g. a VirtualClock in tests)."""
    clock = clock or Clock()
    return Recorder(recorder_settings(rig), build_devices(rig, clock), clock)


def simulate_rig(rig: RigConfig, episodes: int, duration_s: float,
                 keep: Callable[[Device], bool] | None = None) -> list[Manifest]:
    """Record timed episodes of a simulated rig on a virtual clock: the live recording path, as
    fast as the machine renders. `keep` picks a subset of the devices (e.g. no cameras)."""
    if not all(cfg.simulated for cfg in rig.devices):
        raise ValueError("a virtual clock needs every device simulated (a real one cannot wait for it)")
    clock = VirtualClock()
    devices = [d for d in build_devices(rig, clock) if keep is None or keep(d)]
    return record_episodes(Recorder(recorder_settings(rig), devices, clock), episodes, duration_s)


def load_replay_for(rig: RigConfig, path: Path | str) -> Replay:
    """The episode at `path`, ready to replay on this rig; ReplayError (one line) if it cannot be read
    or was recorded by a different embodiment or set of hands."""
    replay = load_replay(path)
    meta = replay.meta
    if meta.embodiment != rig.rig.embodiment or sorted(meta.sides) != sorted(rig.sides):
        raise ReplayError(
            f"cannot replay {replay.path.name} on rig {rig.rig.id}: the episode is {meta.embodiment} "
            f"[{', '.join(sorted(meta.sides))}], the rig is {rig.rig.embodiment} [{', '.join(sorted(rig.sides))}]"
        )
    return replay


def replay_recorder(rig: RigConfig, replay: Replay, speed: float = 1.0, loop: bool = False,
                    clock: Clock | None = None, lead_s: float = 0.0) -> Recorder:
    """A recorder whose devices are the replayed episode's (the rig gives data root, session choices
    and recorder tuning); the episode metadata's device entries describe them."""
    clock = clock or Clock()
    devices = replay.devices(clock, speed=speed, loop=loop, lead_s=lead_s)
    return Recorder(replace(recorder_settings(rig), device_info=replay.device_info()), devices, clock)


def replay_rig(rig: RigConfig, replay: Replay, episodes: int, duration_s: float, loop: bool = False) -> list[Manifest]:
    """`--speed max`: timed episodes of a replay on a virtual clock, as fast as the file reads. The
    replay begins when the first episode starts, so that episode holds the original's messages
    with their stamps shifted by a constant."""
    clock = VirtualClock()
    recorder = replay_recorder(rig, replay, 1.0, loop, clock, lead_s=LEAD_S)
    return record_episodes(recorder, episodes, duration_s, lead_s=LEAD_S)
