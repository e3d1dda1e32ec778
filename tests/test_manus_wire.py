"""The Manus bridge's wire format (devices/manus_wire.py), pure functions: every test checks the round
trip, the skeleton parsed back equals the simulated one to the printing's precision; unusable
messages and glove blocks are refused with their reason. The adapter on real sockets is
tests/test_manus.py."""
from __future__ import annotations

import numpy as np
import pytest

from devices.manus_wire import (
    BadMessage,
    ManusMapping,
    bone_axis_agreement,
    check_address,
    format_message,
    parse_axes,
    parse_message,
    to_wrist,
)
from devices.sim.hand_model import hand_skeleton
from tests.manus_helpers import assert_simulated, glove, good_fields, message, wire, with_field


@pytest.mark.parametrize("side", ["right", "left"])
@pytest.mark.parametrize("kind", ["power", "pinch_index", "pinch_middle"])
def test_a_printed_simulated_skeleton_parses_back_to_itself(side, kind):
    for g in (0.0, 0.37, 0.8, 1.0):
        raw = format_message([("45a7fc8f", *wire(side, g, kind))])
        assert len(raw.decode().split(",")) == 176
        msg = parse_message(raw)
        assert [x.serial for x in msg.gloves] == ["45a7fc8f"] and not msg.rejected
        assert_simulated(*to_wrist(msg.gloves[0], ManusMapping()), side, g, kind)


def test_other_mappings_round_trip_and_the_default_maps_the_bridge_axes_onto_ours():
    r = np.array([0.2, -0.3, 0.1, 0.9]) / np.linalg.norm([0.2, -0.3, 0.1, 0.9])
    for mapping in (ManusMapping(nodes="thumb_first"), ManusMapping(root="hand", axes="-y,x,-z"),
                    ManusMapping(axes="x,y,z", nodes="thumb_first", root="hand")):
        raw = format_message([("a1", *wire("left", 0.6, "pinch_index", mapping, rotation=r))])
        assert_simulated(*to_wrist(parse_message(raw).gloves[0], mapping), "left", 0.6, "pinch_index")
    # The default: the bridge's +z (forward) is our +x (toward the fingers), its -x our +y, its +y our +z.
    assert parse_axes("z,-x,y") @ np.array([0.0, 0.0, 1.0]) == pytest.approx([1.0, 0.0, 0.0])
    assert parse_axes("z,-x,y") @ np.array([-1.0, 0.0, 0.0]) == pytest.approx([0.0, 1.0, 0.0])
    thumb_first = ManusMapping(nodes="thumb_first")
    wp, _ = wire("right", 0.5, mapping=thumb_first, root=(0, 0, 0))
    assert np.allclose(wp[4], parse_axes("z,-x,y").T @ hand_skeleton(0.5, "right")[0][24])  # the thumb tip
    for bad in ("x,y", "x,x,y", "x,y,w", "2x,y,z"):
        with pytest.raises(ValueError, match="signed permutation"):
            parse_axes(bad)
    with pytest.raises(ValueError, match="node order"):
        ManusMapping(nodes="windows")
    with pytest.raises(ValueError, match="root"):
        ManusMapping(root="world")


def test_two_gloves_and_joint_angles_are_recognised():
    msg = parse_message(message(("6BB82CE1", "right", 0.2), ("b8852964", "left", 0.9)))
    assert [g.serial for g in msg.gloves] == ["6BB82CE1", "b8852964"]
    assert_simulated(*to_wrist(msg.gloves[1], ManusMapping()), "left", 0.9)
    angles = np.arange(40, dtype=float)
    msg = parse_message(",".join(f"{v:.6f}" for v in angles).encode())
    assert not msg.gloves and np.array_equal(msg.joint_angles.left, angles[:20])
    assert np.array_equal(msg.joint_angles.right, angles[20:])


@pytest.mark.parametrize("raw, kind", [
    (b"\xff\xfe garbage", "not_utf8"),
    (b"", "field_count"),
    (b"hello world", "field_count"),
    (",".join(good_fields()[:175]).encode(), "field_count"),
    (",".join(good_fields() + ["0.0"]).encode(), "field_count"),
    (",".join(good_fields() * 2 + ["x"]).encode(), "field_count"),
    (",".join(good_fields() * 3).encode(), "field_count"),
    (with_field(0, "not a serial!"), "bad_serial"),
    (with_field(0, ""), "bad_serial"),
    (with_field(0, "x" * 65), "bad_serial"),
    (b"1" * 70000, "too_long"),
    (",".join(["1.0"] * 39 + ["abc"]).encode(), "not_a_number"),
    (",".join(["1.0"] * 39 + ["nan"]).encode(), "non_finite"),
])
def test_unusable_messages_are_refused_with_their_reason(raw, kind):
    with pytest.raises(BadMessage) as info:
        parse_message(raw)
    assert info.value.kind == kind


@pytest.mark.parametrize("index, value, kind", [
    (5, "nan", "non_finite"), (1, "inf", "non_finite"), (9, "-inf", "non_finite"), (1, "1e999", "non_finite"),
    (6, "-1E999", "non_finite"), (20, "0x12", "not_a_number"), (30, "1.5e-3", None),
    (20, "", "not_a_number"), (4, "0.0", "bad_quaternion"), (7 * 10 + 1, "3.5", "implausible"),
])
def test_a_bad_glove_block_is_refused_alone(index, value, kind):
    fields = good_fields()
    for i in range(4, 8):  # make node 0's quaternion all-zero when the case needs a bad one
        fields[i] = "0.0" if kind == "bad_quaternion" else fields[i]
    fields[index] = value
    other = message(("b8852964", "left", 0.3)).decode()
    msg = parse_message((",".join(fields) + "," + other).encode())
    if kind is None:  # a valid number in exponent notation: both gloves kept
        assert [g.serial for g in msg.gloves] == ["45a7fc8f", "b8852964"] and not msg.rejected
        return
    assert [g.serial for g in msg.gloves] == ["b8852964"]
    assert [(e.kind, e.serial) for e in msg.rejected] == [(kind, "45a7fc8f")]


def test_bone_axes_of_the_simulated_hand_agree_with_the_contract_and_a_wrong_convention_shows():
    pos, quat = hand_skeleton(0.6, "right")
    assert bone_axis_agreement(pos, quat) > 0.999
    turned = np.array([0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)])  # each bone's x axis turned onto its y
    from devices.manus_wire import _qmul
    assert abs(bone_axis_agreement(pos, _qmul(quat, np.broadcast_to(turned, quat.shape)))) < 0.2


def test_addresses_and_serials_are_checked_where_they_enter():
    assert check_address("tcp://localhost:8000") == "tcp://localhost:8000"
    for bad in ("localhost:8000", "tcp://host", "tcp://host:0", "tcp://host:70000", "udp://x:1", "tcp://a b:1"):
        with pytest.raises(ValueError, match="tcp://host:port"):
            check_address(bad)
    with pytest.raises(ValueError, match="serial"):
        glove("tcp://127.0.0.1:9", serial="12 34")
