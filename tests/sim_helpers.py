"""What the simulated-device tests share (tests/test_sim_devices.py, tests/test_sim_tracking_camera.py):
the registry's simulated twin of a device config, a two-handed world, a JPEG frame decoded."""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from contract.samples import JpegImage
from devices.clock import Clock
from devices.config import SimulationConfig
from devices.registry import DeviceContext, make_device
from devices.sim import SimWorld


def decode(img: JpegImage) -> np.ndarray:
    out = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR)
    assert out is not None
    return out


def make_sim_device(cfg, world: SimWorld, epoch_mono_ns: int, sides) -> object:
    """The registry's simulated twin for `cfg` on the live clock."""
    cfg = dataclasses.replace(cfg, simulated=True)
    return make_device(cfg, DeviceContext(clock=Clock(), sides=tuple(sides), world=world, epoch_mono_ns=epoch_mono_ns))


def two_hand_world() -> SimWorld:
    return SimWorld(SimulationConfig(seed=3), ["left", "right"])
