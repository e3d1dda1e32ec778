"""The frame chain cube -> wrist -> glove -> robot hand base (docs/FORMAT.md, "Frames and orientation
conventions"), checked where each link is used: the dataset's EE pose follows the rendered cube's
own axes through the whole pipeline, R_CUBE_GLOVE puts the hand behind the cube's mounting face,
and the robot hand descriptions carry the glove's wrist-frame axes."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from app.config import load_rig_config
from app.wiring import recorder_settings
from devices.clock import VirtualClock
from devices.registry import DeviceContext, make_device
from recorder.recorder import Recorder
from recorder.timed import record_episodes
from contract import topics as T
from devices.sim.hand_model import hand_skeleton
from devices.sim.world import SimWorld
from contract.skeleton import TIPS
from contract.wrist_cube import CUBE_EDGE_M, R_CUBE_GLOVE, WRIST_OFFSET_M, wrist_cube
from contract.reader import EpisodeReader
from trainer.hands.model import HandModel
from trainer.process.align import interp_poses
from trainer.process.config import FilterConfig, ProcessConfig
from trainer.process.dataset import Dataset
from trainer.process.representation import rot6d_to_matrix
from trainer.process.retarget import retarget_episode
from trainer.process.runner import process_store
from trainer.store import RawStore
from tests.conftest import CONFIGS

OFFSET = np.asarray(WRIST_OFFSET_M)
SIDES = ("left", "right")
TURNS = {axis: Rotation.from_rotvec(np.pi / 2 * np.eye(3)[k]).as_matrix() for k, axis in enumerate("xyz")}
SECONDS = 2.0  # per episode: 60 dataset steps at 30 Hz, enough for the medians and p95s compared below
MIN_STEPS = int(0.9 * SECONDS * 30)  # steps compared: all but those at the ends (interpolation range)


class _TurnedWorld(SimWorld):
    """The simulated scene with each cube turned by a fixed rotation about its own axes (about its
    centre, so it stays in view where the scene keeps it). The wrist pose, and so the truth the
    devices record, is derived from the cube pose and follows the turn."""

    def __init__(self, config, sides, turn: np.ndarray) -> None:
        super().__init__(config, sides)
        self.turn = np.array(turn, float)
        self.turn.setflags(write=False)

    def cube_in_camera(self, side: str, t: float) -> tuple[np.ndarray, np.ndarray]:
        R, p = super().cube_in_camera(side, t)
        return R @ self.turn, p


def _episode(root: Path, turn: np.ndarray) -> dict:
    """Record one bimanual episode of the turned scene, process it; its dataset rows by hand."""
    rig = load_rig_config(CONFIGS / "sim-bimanual.yaml", root / "rec")
    rig.simulation.occlusion_share = 0.0  # every frame tracked: the comparison is about frames, not gaps
    rig.simulation.out_of_view_share = 0.0
    world = _TurnedWorld(rig.simulation, list(rig.sides), turn)
    clock = VirtualClock()
    ctx = DeviceContext(clock=clock, sides=tuple(rig.sides), world=world, epoch_mono_ns=clock.mono_ns())
    devices = [make_device(c, ctx) for c in rig.devices]
    manifest, = record_episodes(Recorder(recorder_settings(rig), devices, clock), 1, SECONDS)
    RawStore(root / "store").import_recorder_data(root / "rec")
    # The quality filter drops episodes under 2 s, and a 2 s recording measures a hair less: let it through.
    config = ProcessConfig(filters=FilterConfig(min_duration_s=1.0))
    summary = process_store(root / "store", config, workers=0, progress=False)
    assert summary.kept, summary.outcomes
    ds = Dataset(root / "store" / "datasets" / "human-bimanual.zarr")
    assert list(ds.attrs["sides"]) == list(SIDES)
    ee = ds.array("ee_pose").astype(float).reshape(-1, 2, 9)
    return {"t": ds.array("t_ns"), "since_start": ds.array("t_ns") - manifest.start_unix_ns,
            "p": ee[:, :, :3], "R": rot6d_to_matrix(ee[:, :, 3:]), "mcap": RawStore(root / "store").episodes()[0].path}


@pytest.fixture(scope="module")
def episodes(tmp_path_factory) -> dict[str, dict]:
    """The same scene untouched ("none") and with the cubes turned 90 degrees about x, y and z."""
    turns = {"none": np.eye(3), **TURNS}
    return {name: _episode(tmp_path_factory.mktemp(f"turn_{name}"), R) for name, R in turns.items()}


def _at(ep: dict, since_start: np.ndarray, s: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One hand's dataset pose at other times since the episode start (SLERP / linear)."""
    x = ep["since_start"].astype(float)
    ok = (since_start >= x[0]) & (since_start <= x[-1])
    R = Slerp(x, Rotation.from_matrix(ep["R"][:, s]))(since_start[ok]).as_matrix()
    p = np.stack([np.interp(since_start[ok], x, ep["p"][:, s, k]) for k in range(3)], axis=1)
    return ok, p, R


@pytest.mark.parametrize("axis", list(TURNS))
def test_turning_the_cube_about_a_wrist_axis_turns_the_dataset_ee_pose_the_same_way(episodes, axis):
    base, turned, turn = episodes["none"], episodes[axis], TURNS[axis]
    for s, side in enumerate(SIDES):
        ok, p, R = _at(turned, base["since_start"], s)
        assert ok.sum() >= MIN_STEPS, ok.sum()  # steps compared
        R0, p0 = base["R"][ok, s], base["p"][ok, s]
        # The change seen from the wrist itself (R0^T R) is the turn, about the same (wrist) axis.
        seen = Rotation.from_matrix(np.swapaxes(R0, 1, 2) @ R)
        err = np.degrees((seen * Rotation.from_matrix(turn).inv()).magnitude())
        # A mistaken convention errs by 90-180 degrees (R^T stored, glove axes for y / z, a turn about
        # the camera's axis); cleanup (clipping, smoothing) of two different paths differs by a little.
        assert np.median(err) < 1.0 and np.percentile(err, 95) < 3.0, (side, np.median(err), np.percentile(err, 95))
        mean_turn = np.degrees(seen.mean().as_rotvec())
        assert abs(mean_turn["xyz".index(axis)] - 90.0) < 1.0, (side, mean_turn)
        # The wrist sits WRIST_OFFSET_M along the cube's own axes: turning the cube about its centre
        # moves the wrist by R0 (turn - I) offset (0.14 m for x and y; a wrong offset frame or sign
        # errs by that much or twice as much).
        expected = p0 + np.einsum("nij,j->ni", R0, turn @ OFFSET - OFFSET)
        dist = np.linalg.norm(p - expected, axis=1) * 1000
        assert np.median(dist) < 5.0 and np.percentile(dist, 95) < 20.0, (side, np.median(dist), np.percentile(dist, 95))


def test_the_dataset_ee_pose_is_the_wrist_with_the_cube_axes_in_the_camera_frame(episodes):
    """Against the simulation's truth (/sim/<side>/wrist_pose: cube axes, wrist offset applied)."""
    ep = episodes["none"]
    with EpisodeReader(ep["mcap"], ground_truth=True) as reader:
        for s, side in enumerate(SIDES):
            msgs = list(reader.messages([T.sim_wrist_pose(side)]))
            t = np.array([m.publish_time_ns for m in msgs], np.int64)
            p, q, ok = interp_poses(t, np.stack([m.payload.position for m in msgs]),
                                    np.stack([m.payload.orientation for m in msgs]), ep["t"])
            assert ok.sum() >= MIN_STEPS
            rot = np.degrees((Rotation.from_quat(q[ok]).inv() * Rotation.from_matrix(ep["R"][ok, s])).magnitude())
            dist = np.linalg.norm(p[ok] - ep["p"][ok, s], axis=1) * 1000
            assert np.median(rot) < 1.0 and np.median(dist) < 5.0, (side, np.median(rot), np.median(dist))


def test_the_glove_wrist_frame_in_the_cube_frame():
    R = R_CUBE_GLOVE
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0) and np.allclose(R @ R, np.eye(3))
    assert np.allclose(R @ [1, 0, 0], [1, 0, 0])  # the cube's x points to the fingers, as the glove's
    # The back of the hand (glove +z) faces the cube: from the wrist toward the cube centre.
    assert np.allclose(R @ [0, 0, 1], -OFFSET / np.linalg.norm(OFFSET))
    for side in SIDES:
        assert wrist_cube(side).marker_on("+Z") is None  # the face mounted on the glove has no marker
        # Through the chain (glove -> wrist -> cube), the whole simulated hand, open and closed, lies
        # behind the mounting face (+Z), never inside the cube or in front of it.
        for grasp in (0.0, 0.5, 1.0):
            nodes, _ = hand_skeleton(grasp, side)
            in_cube = OFFSET + nodes @ R.T
            assert np.all(in_cube[:, 2] > CUBE_EDGE_M / 2), (side, grasp, in_cube[:, 2].min())
        open_hand = OFFSET + hand_skeleton(0.0, side)[0] @ R.T
        assert open_hand[TIPS["middle"], 0] > 0.15  # the fingers reach out along the cube's +x


@pytest.mark.parametrize("hand", ["leap_v2", "leap_v1"])
@pytest.mark.parametrize("side", SIDES)
def test_the_robot_hand_base_has_the_glove_wrist_axes(hand, side):
    """Retargeting maps the glove's wrist frame onto the hand's base frame unrotated (R = I), so the
    hand description must have the same axes: fingers along +x, the thumb toward +y on a right hand
    (-y on a left), the palm facing -z."""
    grasps = np.linspace(0.0, 1.0, 25)
    keypoints = np.stack([hand_skeleton(g, side)[0] for g in grasps])
    result, _ = retarget_episode(keypoints, hand, side)
    model = HandModel.load(hand, side)
    tips = model.tips(result.q)  # (N, F, 3) in the base frame
    f = {name: i for i, name in enumerate(model.fingers)}
    open_ = tips[0]
    fingers = [n for n in ("index", "middle", "ring", "pinky") if n in f]
    assert all(open_[f[n], 0] > 0.05 for n in fingers), open_
    y = [open_[f[n], 1] for n in fingers]  # from the index to the little finger: away from the thumb
    toward_thumb = 1.0 if side == "right" else -1.0
    assert np.all(np.diff(y) * toward_thumb < 0), (side, y)
    assert (open_[f["thumb"], 1] - open_[f["middle"], 1]) * toward_thumb > 0.02
    for n in fingers + ["thumb"]:
        z = tips[:, f[n], 2]
        assert z.min() < z[0] - 0.02 and z.max() < z[0] + 0.005, (n, z[0], z.min(), z.max())
