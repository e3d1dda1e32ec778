"""The simulated devices: cube geometry, glove, palm cameras, robot, pacing (the tracking camera's
render: tests/test_sim_tracking_camera.py)."""
from __future__ import annotations

import xml.etree.ElementTree as ET

import cv2
import numpy as np
import pytest
import yaml

from contract import skeleton, topics
from contract.hands import NUM_JOINTS, hand_joints, joint_names
from contract.samples import JointPositions, Pose, Skeleton
from contract.wrist_cube import wrist_cube
from devices.base import DeviceError
from devices.clock import VirtualClock
from devices.config import (
    GloveConfig,
    PalmCameraConfig,
    RobotConfig,
    SimulationConfig,
    TrackingCameraConfig,
)
from devices.sim import (
    SimGlove,
    SimPalmCamera,
    SimRobot,
    SimTrackingCamera,
    SimWorld,
)
from devices.sim.hand_model import PALM_CENTRE, hand_skeleton
from tests.conftest import SHARED, needs_shared
from tests.sim_helpers import decode, make_sim_device, two_hand_world

REFERENCE = SHARED / "reference"
needs_reference = needs_shared


@pytest.fixture(scope="module")
def world_lr() -> SimWorld:
    return two_hand_world()


# ----- hardware descriptions ---------------------------------------------------------------------
@needs_reference
def test_cube_corners_match_reference_exactly():
    ref = yaml.safe_load((REFERENCE / "wrist_cube.yaml").read_text())
    for side in ("left", "right"):
        cube = wrist_cube(side)
        assert cube.dictionary == getattr(cv2.aruco, ref["dictionary"])
        assert (cube.cube_edge_m, cube.marker_edge_m) == (ref["cube_edge_m"], ref["marker_edge_m"])
        assert list(cube.wrist_offset_m) == ref["wrist_offset_m"]
        markers = ref["hands"][side]["markers"]
        assert set(markers) == set(cube.markers)
        for marker_id, m in markers.items():
            assert cube.markers[marker_id].face == m["face"]
            expected = np.array(m["corners"], dtype=float)
            assert np.array_equal(cube.markers[marker_id].corners, expected), (side, marker_id)
        assert cube.marker_on("+Z") is None


def test_skeleton_contract():
    assert skeleton.NUM_NODES == len(skeleton.NODE_NAMES) == len(skeleton.PARENTS) == 25
    assert skeleton.NODE_NAMES[0] == "hand_root" and skeleton.PARENTS[0] == -1
    for finger, nodes in skeleton.FINGERS.items():
        assert skeleton.MID_AND_TIP[finger] == nodes[-2:]
        assert skeleton.PARENTS[nodes[0]] == 0
        assert all(skeleton.PARENTS[b] == a for a, b in zip(nodes, nodes[1:]))
    assert skeleton.MID_AND_TIP == {
        "thumb": (23, 24), "index": (4, 5), "middle": (9, 10), "ring": (19, 20), "pinky": (14, 15)
    }


@needs_reference
@pytest.mark.parametrize("hand", ["leap_v1", "leap_v2"])
@pytest.mark.parametrize("urdf_side", ["left", "right"])
def test_hand_joint_limits_are_the_urdf_limits(hand, urdf_side):
    root = ET.parse(REFERENCE / "hands" / f"{hand}_{urdf_side}.urdf").getroot()
    limits = {
        j.get("name"): (float(j.find("limit").get("lower")), float(j.find("limit").get("upper")))
        for j in root.findall("joint")
        if j.get("type") == "revolute"
    }
    joints = hand_joints(hand, urdf_side)
    assert len(joints) == NUM_JOINTS[hand]
    driven = [u for j in joints for u in j.urdf_joints]
    assert sorted(driven) == sorted(limits)  # every URDF joint is driven by exactly one motor
    for j in joints:
        for u in j.urdf_joints:
            assert limits[u] == pytest.approx((j.lower, j.upper), abs=1e-9), (j.name, u)


# ----- world -------------------------------------------------------------------------------------
def test_world_trajectory(world_lr):
    ts = np.arange(0.0, 600.0, 0.1)
    for side, sign in (("left", -1), ("right", 1)):
        poses = [world_lr.cube_in_camera(side, t) for t in ts]
        p = np.array([x[1] for x in poses])
        assert np.all(sign * p[:, 0] > 0.09)  # each hand keeps to its half: they never meet
        assert 0.38 < p[:, 2].min() and p[:, 2].max() < 1.32
        facing = np.array([(R[:, 2] @ q) / np.linalg.norm(q) for R, q in poses])
        assert facing.min() > 0.5  # the -Z marker faces the camera, the glove's +Z face away
        out = 1.0 - np.mean([world_lr.in_view(side, t) for t in ts])
        occ = np.mean([world_lr.occluded(side, t) for t in ts])
        assert 0.01 < out < 0.06 and 0.04 < occ < 0.13
        g = np.array([world_lr.grasp(side, t) for t in ts])
        assert g.min() >= 0.0 and g.max() <= 1.0 and 0.2 < np.mean(g > 0.1) < 0.7
        step = np.linalg.norm(np.diff(p, axis=0), axis=1)
        assert step.max() < 0.25  # 0.1 s apart: smooth, no jumps
    np.testing.assert_allclose(world_lr.cube_in_camera("left", world_lr.period_s)[1],
                               world_lr.cube_in_camera("left", 0.0)[1], atol=1e-6)


def test_sample_is_deterministic(world_lr):
    twin = SimWorld(SimulationConfig(seed=3), ["left", "right"])
    a = SimTrackingCamera(TrackingCameraConfig(name="tracking"), world_lr, 0, ["left", "right"])
    b = SimTrackingCamera(TrackingCameraConfig(name="tracking"), twin, 0, ["left", "right"])
    ra, rb = a.sample(12.34), b.sample(12.34)
    assert ra[0].payload.data == rb[0].payload.data == a.sample(12.34)[0].payload.data
    g1 = SimGlove(GloveConfig(name="g", side="left"), world_lr, 0)
    g2 = SimGlove(GloveConfig(name="g", side="left"), twin, 0)
    np.testing.assert_array_equal(g1.sample(7.5)[0].payload.positions, g2.sample(7.5)[0].payload.positions)
    other = SimWorld(SimulationConfig(seed=4), ["left", "right"])
    assert not np.allclose(other.cube_in_camera("left", 12.34)[1], world_lr.cube_in_camera("left", 12.34)[1])


# ----- glove, palm cameras, robot ----------------------------------------------------------------
def test_glove_skeleton(world_lr):
    glove = SimGlove(GloveConfig(name="g", side="right"), world_lr, 0)
    ts = np.arange(0.0, 60.0, 1 / 120)
    grasp = np.array([world_lr.grasp("right", t) for t in ts])
    t_open, t_closed = ts[np.argmin(grasp)], ts[np.argmax(grasp)]
    assert grasp.max() > 0.6
    tips = [skeleton.TIPS[f] for f in skeleton.FINGERS]
    dists = []
    for t in (t_open, t_closed):
        noisy, truth = glove.sample(t)
        assert noisy.topic == topics.glove_skeleton("right") and truth.topic == topics.sim_glove_keypoints("right")
        assert noisy.capture_mono_ns is None and truth.capture_mono_ns == glove.capture_ns(t)
        for r in (noisy, truth):
            s = r.payload
            assert isinstance(s, Skeleton) and s.frame_id == topics.wrist_frame("right")
            assert s.positions.shape == (25, 3) and s.orientations.shape == (25, 4)
            np.testing.assert_allclose(np.linalg.norm(s.orientations, axis=1), 1.0, atol=1e-9)
        err = noisy.payload.positions[1:] - truth.payload.positions[1:]
        assert 0.0005 < err.std() < 0.002
        dists.append(np.linalg.norm(truth.payload.positions[tips] - PALM_CENTRE, axis=1))
    assert np.all(dists[1] < dists[0] - 0.02)  # every fingertip comes toward the palm
    levels = [np.linalg.norm(hand_skeleton(g)[0][tips] - PALM_CENTRE, axis=1) for g in np.linspace(0, 1, 6)]
    assert np.all(np.diff(levels, axis=0) < 0)
    left, _ = hand_skeleton(0.5, "left")
    np.testing.assert_allclose(left * [1, -1, 1], hand_skeleton(0.5, "right")[0])


@pytest.mark.parametrize("rotation", [0, 180])
def test_palm_frames(world_lr, rotation):
    cam = SimPalmCamera(PalmCameraConfig(name="p", side="left", role="pinky", rotation=rotation), world_lr, 0)
    frames = []
    for t in (1.0, 1.0 + 1 / 60, 20.0):
        (r,) = cam.sample(t)
        assert r.topic == topics.palm_image("left", "pinky")
        assert r.payload.frame_id == topics.palm_frame("left", "pinky")
        frames.append(decode(r.payload).astype(float))
        assert frames[-1].shape == (240, 320, 3)
    assert np.mean(np.abs(frames[2] - frames[0])) > 10.0  # distant times look different
    assert np.mean(np.abs(frames[1] - frames[0])) < np.mean(np.abs(frames[2] - frames[0]))


@pytest.mark.parametrize("hand", ["leap_v1", "leap_v2"])
@pytest.mark.parametrize("side", ["left", "right"])
def test_robot_joints_within_limits(hand, side):
    world = SimWorld(SimulationConfig(seed=5), [side])
    robot = make_sim_device(RobotConfig(name="r", side=side, hand=hand), world, 0, [side])
    assert isinstance(robot, SimRobot)
    joints = hand_joints(hand, side)
    lower, upper = np.array([j.lower for j in joints]), np.array([j.upper for j in joints])
    qs = []
    for t in np.arange(0.0, 40.0, 0.2):
        pose, js = (r.payload for r in robot.sample(t))
        assert isinstance(pose, Pose) and pose.frame_id == topics.ROBOT_BASE_FRAME
        assert isinstance(js, JointPositions) and js.names == joint_names(hand)
        assert len(js.names) == len(js.positions) == (16 if hand == "leap_v1" else 17)
        assert np.all(js.positions >= lower) and np.all(js.positions <= upper)
        qs.append(js.positions)
    assert np.ptp(np.array(qs), axis=0).max() > 0.5  # the hand opens and closes


# ----- pacing, unplugging ------------------------------------------------------------------------
def _capture_ns(readings) -> int:
    """When a set of readings was captured: its ground-truth reading's capture time."""
    return next(r.capture_mono_ns for r in readings if r.capture_mono_ns is not None)


def test_paced_read_rate_and_timestamps(world_lr):
    clock = VirtualClock()
    epoch = clock.mono_ns()
    glove = SimGlove(GloveConfig(name="g", side="left", fps=120.0, latency_ms=5.0), world_lr, epoch, clock)
    cam = SimTrackingCamera(TrackingCameraConfig(name="tracking", fps=60.0, resolution=(320, 240)), world_lr, epoch,
                            ["left", "right"], clock)
    end = epoch + 1_000_000_000  # one virtual second (a small camera frame: pacing does not depend on it)
    results: dict[str, list] = {}

    def reader(dev):
        def run():
            dev.open()
            got = []
            while True:
                readings = dev.read()
                if _capture_ns(readings) >= end:  # the first capture after that second: done
                    break
                got.append((readings, clock.mono_ns()))
            dev.close()
            results[dev.name] = got
        return run

    with clock.attached():
        threads = [clock.thread(reader(d), f"read-{d.name}") for d in (glove, cam)]
        for th in threads:
            th.start()
        clock.sleep(1.1)  # every capture of the first second (and the one after) has arrived by then
        assert set(results) == {"g", "tracking"}
        assert all(clock.join(th, 1.0) for th in threads)
    g, c = results["g"], results["tracking"]
    assert len(g) == 120 and len(c) == 60  # exactly one second of frames: none lost, none extra
    assert c[0][0][0].topic == topics.TRACKING_CALIBRATION and c[0][0][0].latched
    assert not any(r.latched for rs, _ in c[1:] for r in rs)
    for dev, got in ((glove, g), (cam, c)):
        captures = [_capture_ns(rs) for rs, _ in got]
        assert captures == [dev.capture_ns(k / dev.fps) for k in range(len(got))]  # on the frame grid, no gaps
        for k, (cap, (_, receipt)) in enumerate(zip(captures, got)):
            assert receipt >= cap + dev.latency_ns
            assert receipt == dev.arrival_ns(k)  # delivered the moment it arrives (latency + jitter)


def test_late_reader_loses_the_oldest_frames_not_the_newest(world_lr):
    clock = VirtualClock()
    glove = SimGlove(GloveConfig(name="g", side="left", fps=100.0, latency_ms=0.0), world_lr, clock.mono_ns(), clock)
    assert glove.queue_frames == 5  # 50 ms of frames wait for a late reader
    with clock.attached():
        glove.open()
        first = glove.read()[1].capture_mono_ns
        clock.sleep(0.2)  # 20 frame periods: the queue overflowed
        resumed = clock.mono_ns()
        got, receipts = [], []
        for _ in range(glove.queue_frames + 1):
            got.append(glove.read()[1].capture_mono_ns)
            receipts.append(clock.mono_ns())
    assert first == glove.capture_ns(0.0)
    # Frame 20 is the newest captured by the time the reader is back: frames 1-15 are lost, the
    # five newest (16-20) were queued, and frame 21 is a new capture.
    assert got == [glove.capture_ns(k / glove.fps) for k in range(16, 22)]
    assert all(receipt >= cap for receipt, cap in zip(receipts, got))  # never delivered before its capture
    # The queued frames come at once (or as they arrive), then the reader waits for new captures:
    # no endless burst.
    assert receipts == [max(resumed, glove.arrival_ns(k)) for k in range(16, 22)]
    assert got[-1] > resumed and receipts[-1] == glove.arrival_ns(21) > resumed


def test_unplug_and_replug(world_lr):
    clock = VirtualClock()
    glove = SimGlove(GloveConfig(name="g", side="right", fps=5.0, latency_ms=0.0), world_lr, clock.mono_ns(), clock)

    def pull_the_cable():
        clock.sleep(0.05)
        glove.unplug()

    with clock.attached():
        glove.open()
        glove.read()
        t0 = clock.mono_ns()
        puller = clock.thread(pull_the_cable, "unplug")
        puller.start()
        with pytest.raises(DeviceError, match="unplugged"):
            glove.read()  # blocked until the next frame, 200 ms on, but woken by the unplug
        assert clock.mono_ns() - t0 == 50_000_000  # at the unplug: well within the 200 ms frame period
        assert clock.join(puller, 1.0)
        with pytest.raises(DeviceError, match="unplugged"):
            glove.open()
        with pytest.raises(DeviceError):
            glove.read()
        glove.replug()
        with pytest.raises(DeviceError):  # the old session died with the unplug: reopen first
            glove.read()
        glove.open()
        assert [r.topic for r in glove.read()] == [topics.glove_skeleton("right"), topics.sim_glove_keypoints("right")]
        glove.close()
