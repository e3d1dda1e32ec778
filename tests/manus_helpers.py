"""What the Manus tests share (tests/test_manus_wire.py, tests/test_manus.py): the bridge's messages
built from the simulated hand (devices.sim.hand_model) in the bridge's layout (its frame, node order
and a hand root away from the origin) and printed as its SDK client prints them (6 decimals), the
check that a skeleton equals the simulated one to that precision, and gloves on the rig's hubs."""
from __future__ import annotations

import numpy as np

from contract.skeleton import NUM_NODES
from devices.clock import Clock
from devices.config import GloveConfig
from devices.manus import Hubs, ManusGlove
from devices.manus_wire import ManusMapping, format_message, from_wrist
from devices.sim.hand_model import hand_skeleton

ROOT_AWAY = (0.31, -0.12, 1.05)  # where a bridge might put the hand root; ours is the origin
ATOL = 2e-6  # 6 printed decimals, twice (a node and the root it is taken from)


def wire(side: str, g: float, kind: str = "power", mapping: ManusMapping = ManusMapping(),
         root=ROOT_AWAY, rotation=(0.0, 0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    pos, quat = hand_skeleton(g, side, kind)
    return from_wrist(pos, quat, mapping, root, rotation)


def message(*gloves: tuple[str, str, float]) -> bytes:
    """A skeleton message for (serial, side, grasp level) gloves."""
    return format_message([(serial, *wire(side, g)) for serial, side, g in gloves])


def assert_simulated(positions: np.ndarray, orientations: np.ndarray, side: str, g: float, kind: str = "power") -> None:
    pos, quat = hand_skeleton(g, side, kind)
    assert positions.shape == (NUM_NODES, 3) and orientations.shape == (NUM_NODES, 4)
    assert np.all(positions[0] == 0.0), "node 0 is the wrist frame's origin"
    np.testing.assert_allclose(positions, pos, atol=ATOL)
    sign = np.sign((orientations * quat).sum(axis=1, keepdims=True))  # q and -q are one rotation
    np.testing.assert_allclose(orientations * sign, quat, atol=ATOL)


def good_fields() -> list[str]:
    return message(("45a7fc8f", "right", 0.5)).decode().split(",")


def with_field(index: int, value: str) -> bytes:
    fields = good_fields()
    fields[index] = value
    return ",".join(fields).encode()


HUBS = Hubs()  # the test rig's bridge connections: gloves on one address share its socket


def glove(address: str, serial: str | None = "45a7fc8f", side: str = "right", name: str | None = None,
          silence_s: float = 1.0, mapping: ManusMapping | None = None) -> ManusGlove:
    cfg = GloveConfig(name=name or f"{side}_glove", side=side, driver="manus", address=address, serial=serial)
    return ManusGlove(cfg, Clock(), mapping, silence_s=silence_s, hubs=HUBS)
