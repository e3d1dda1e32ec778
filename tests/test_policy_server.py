"""Inference for the robot (trainer/infer, `dexwild serve-policy`): a tiny policy trained for a few steps on the
simulated datasets, loaded from its checkpoint, predicting chunks in robot units; temporal ensembling on
hand-made chunks; the server as a real subprocess answering this process over its socket."""
from __future__ import annotations

import argparse
import math
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from app.serve_policy import add_arguments, main
from tests.conftest import CONFIGS, REPO
from tests.helpers import one_line, wait_for_line
from trainer.data import DatasetSpec, Normalizer, ReplayBuffer
from trainer.data.augment import decode_jpeg, eval_image
from trainer.data.samples import action_chunk
from trainer.infer import (ActionChunk, EnsembleConfig, Observation, ObservationError, PolicyClient,
                           PolicyServerError, TemporalEnsembler, absolute_targets, relative_actions)
from trainer.infer.ensemble import weights
from trainer.infer.runner import PolicyRunner
from trainer.infer.server import PolicyServer
from trainer.infer.wire import MAGIC, PREFIX, Limits, encode, receive
from trainer.process.representation import rot6d
from trainer.train import CheckpointError, load_checkpoint, load_train_config, train

STEPS = 2  # optimizer steps: the tests check the plumbing, not what the policy learnt


def _train(datasets: dict[str, Path], out: Path, kind: str) -> Path:
    c = load_train_config(CONFIGS / "train" / "tiny.yaml")
    c.data.datasets = [DatasetSpec(datasets["robot"], weight=1), DatasetSpec(datasets["human"], weight=2)]
    c.data.num_workers, c.data.batch_size = 0, 4
    c.out, c.tensorboard, c.cpu_threads, c.validation.every = out, False, 1, 0
    c.policy.kind, c.steps = kind, STEPS
    return train(c, log=lambda _: None).last_checkpoint


@pytest.fixture(scope="module")
def checkpoints(cotraining_datasets, tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("infer")
    threads = torch.get_num_threads()
    # One torch thread: on a small shared machine more threads contend (the tiny U-Net took 10x longer).
    torch.set_num_threads(1)
    yield {kind: _train(cotraining_datasets, root / kind, kind) for kind in ("diffusion", "act")}
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def runner(checkpoints) -> PolicyRunner:
    return PolicyRunner.load(checkpoints["diffusion"])


def _observation(buf: ReplayBuffer, t: int, rows: int) -> Observation:
    """What the robot had at step t of a recorded robot episode: its palm images and last `rows` poses."""
    first, _ = buf.episode_bounds(int(buf.episode_of(t)))
    poses = buf.array("ee_pose")[max(first, t - rows + 1) : t + 1]
    images = {c: decode_jpeg(buf.image_array(c, t)) for c in buf.cameras}
    return Observation(images=images, ee_pose=poses, timestamp=100.0 + t / 30)


def _valid_step(buf: ReplayBuffer) -> int:
    valid = buf.array("valid")
    first, end = buf.episode_bounds(0)
    return next(t for t in range(first + 5, end - 20) if valid[t])


# ---- loading and predicting ----------------------------------------------------------------------------
def test_predict_gives_the_chunk_in_robot_units(runner, checkpoints, cotraining_datasets):
    buf = ReplayBuffer(cotraining_datasets["robot"])
    t = _valid_step(buf)
    lay = runner.layout
    assert (lay.sides, lay.joints, lay.history, lay.cameras) == (1, 17, 1, tuple(buf.cameras))
    obs = _observation(buf, t, lay.poses_needed)
    chunk = runner.predict(obs)
    ta, a = runner.policy.config.horizon, buf.action_dim
    assert chunk.relative.shape == (ta, a) and chunk.ee_pose.shape == (ta, 9) and chunk.hand_joints.shape == (ta, 17)
    assert np.allclose(chunk.timestamps, obs.timestamp + np.arange(1, ta + 1) / 30)
    assert chunk.model_id.startswith("diffusion-") and chunk.model_id.endswith(f"-step{STEPS}")

    # The inputs are the training pipeline's: the dataset's own state row and the evaluation image view.
    ckpt = load_checkpoint(checkpoints["diffusion"])
    robot = Normalizer.from_dict(ckpt["normalizers"][ckpt["robot_normalizer"]])
    human = Normalizer.from_dict(ckpt["normalizers"][1 - ckpt["robot_normalizer"]])
    batch, _, _ = runner.inputs(obs)
    expected_state = robot.normalize("state", buf.array("state")[t : t + 1])
    assert np.allclose(batch["state"][0].numpy(), expected_state, atol=1e-4)
    crop = ckpt["config"]["data"]["augmentation"]["crop_ratio"]
    view = eval_image(obs.images[buf.cameras[0]], lay.image_size, crop)
    assert np.array_equal(batch["images"][0, 0].numpy(), view)

    # Denormalization: the robot's statistics undone (the same noise through the policy by hand).
    runner.generator.manual_seed(7)
    chunk = runner.predict(obs)
    gen = torch.Generator().manual_seed(7)
    raw = runner.policy.predict_action(batch, generator=gen)[0].double().numpy()
    assert np.allclose(chunk.relative, robot.unnormalize("action", raw), atol=1e-5)
    assert not np.allclose(chunk.relative, human.unnormalize("action", raw), atol=1e-3)
    # DDIM's clipped sample stays inside [-1, 1]: the chunk inside the robot dataset's action range (a
    # constant dimension is only centred: within 1 of its value).
    r = robot.ranges["action"]
    lo, hi = np.where(r.max - r.min < 1e-4, r.min - 1, r.min), np.where(r.max - r.min < 1e-4, r.max + 1, r.max)
    assert np.all(chunk.relative >= lo - 1e-6) and np.all(chunk.relative <= hi + 1e-6)
    # ... and the absolute targets are those relative actions applied to the current pose.
    ee0 = obs.ee_pose[-1]
    assert np.allclose(relative_actions(chunk.ee_pose, chunk.hand_joints, ee0, 1)[:, :3], chunk.relative[:, :3])
    assert np.allclose(chunk.hand_joints, chunk.relative[:, 9:])


def test_images_are_squared_to_the_size_the_policy_was_trained_on(runner, checkpoints, cotraining_datasets, tmp_path):
    buf = ReplayBuffer(cotraining_datasets["robot"])
    ckpt = load_checkpoint(checkpoints["diffusion"])
    assert ckpt["layout"]["image_size"] == buf.image_size == runner.layout.dataset_image_size == 224
    # A policy trained on 160-px datasets (`process: image_size: 160`) is given 160-px squares, as its
    # loader gave it: the frame is not resampled through 224 px first.
    ckpt["layout"]["image_size"] = 160
    torch.save(ckpt, tmp_path / "small.pt")
    small = PolicyRunner.load(tmp_path / "small.pt")
    obs = _observation(buf, _valid_step(buf), 1)
    frames = {c: cv2.resize(img, (160, 160), interpolation=cv2.INTER_AREA) for c, img in obs.images.items()}
    batch, _, _ = small.inputs(Observation(frames, obs.ee_pose, obs.timestamp))
    crop = ckpt["config"]["data"]["augmentation"]["crop_ratio"]
    cam = buf.cameras[0]
    assert np.array_equal(batch["images"][0, 0].numpy(), eval_image(frames[cam], small.layout.image_size, crop))
    ckpt["layout"]["image_size"] = "big"
    torch.save(ckpt, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="layout image_size 'big' is not a side in pixels"):
        PolicyRunner.load(tmp_path / "bad.pt")


def test_robot_resolution_images_are_cropped_and_resized(runner, cotraining_datasets):
    buf = ReplayBuffer(cotraining_datasets["robot"])
    obs = _observation(buf, _valid_step(buf), 1)
    rng = np.random.default_rng(0)
    wide = {c: rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for c in buf.cameras}
    batch, _, _ = runner.inputs(Observation(wide, obs.ee_pose, obs.timestamp))
    assert batch["images"].shape == (1, len(buf.cameras), 3, runner.layout.image_size, runner.layout.image_size)
    chunk = runner.predict(Observation(wide, obs.ee_pose, obs.timestamp))
    assert chunk.relative.shape == (runner.policy.config.horizon, buf.action_dim)


def test_absolute_targets_of_a_known_pose():
    # Current pose: at (1, 2, 3), turned 90 degrees about z. A step 0.1 m along its own x, then a turn about z.
    rz = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    current = np.concatenate([[1.0, 2, 3], rot6d(rz)])
    rel = np.concatenate([[0.1, 0, 0], rot6d(rz), np.arange(17) * 0.01])[None]
    pose, joints = absolute_targets(rel, current, sides=1)
    assert np.allclose(pose[0, :3], [1, 2.1, 3])  # its x is the world's y
    assert np.allclose(pose[0, 3:], rot6d(rz @ rz)) and np.allclose(joints[0], np.arange(17) * 0.01)
    assert np.allclose(relative_actions(pose, joints, current, 1), rel)


def test_absolute_targets_invert_the_datasets_chunks(cotraining_datasets):
    buf = ReplayBuffer(cotraining_datasets["robot"])
    t, ta = _valid_step(buf), 8
    ee, joints = buf.array("ee_pose"), buf.array("hand_joints")
    rel, _ = action_chunk(ee, joints, buf.array("valid"), buf.episode_ends, t, ta, 1)
    pose, j = absolute_targets(rel, ee[t], sides=1)
    assert np.allclose(pose[:, :3], ee[t + 1 : t + 1 + ta, :3], atol=1e-5)
    assert np.allclose(pose[:, 3:], ee[t + 1 : t + 1 + ta, 3:], atol=1e-4)
    assert np.allclose(j, joints[t + 1 : t + 1 + ta], atol=1e-6)


def test_act_checkpoint_loads_and_predicts(checkpoints, cotraining_datasets):
    act = PolicyRunner.load(checkpoints["act"].parent.parent, use_ema=False)  # a training out folder: its latest
    buf = ReplayBuffer(cotraining_datasets["robot"])
    chunk = act.predict(_observation(buf, _valid_step(buf), 3))  # more poses than needed: the last ones are used
    assert chunk.model_id.startswith("act-") and chunk.ee_pose.shape == (act.policy.config.horizon, 9)
    assert act.info()["kind"] == "act" and act.info()["cameras"] == buf.cameras
    # The hands, joints and rate are the training data's, as the checkpoint carries them.
    info = act.info()
    assert (info["sides"], info["joints"], info["hz"]) == (len(buf.sides), buf.n_joints, buf.attrs["policy_hz"])
    assert torch.load(checkpoints["act"], weights_only=False)["layout"]["sides"] == buf.sides


def test_missing_unreadable_and_foreign_checkpoints_areone_line(tmp_path):
    assert "no such file" in one_line(CheckpointError, lambda: PolicyRunner.load(tmp_path / "none.pt"))
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint at all")
    assert "unreadable" in one_line(CheckpointError, lambda: PolicyRunner.load(tmp_path / "junk.pt"))
    torch.save({"state_dict": {"w": torch.zeros(2)}}, tmp_path / "foreign.pt")
    assert "not a dexwild training checkpoint" in one_line(CheckpointError,
                                                             lambda: PolicyRunner.load(tmp_path / "foreign.pt"))
    torch.save({"format": "dexwild-train-checkpoint", "version": 1, "step": 1, "model": {}, "normalizers": [],
                "policy": {"config": {"kind": "nonsense"}, "shapes": {}}}, tmp_path / "odd.pt")
    assert "does not make a policy" in one_line(CheckpointError, lambda: PolicyRunner.load(tmp_path / "odd.pt"))
    (tmp_path / "empty").mkdir()
    assert "without checkpoints" in one_line(CheckpointError, lambda: PolicyRunner.load(tmp_path / "empty"))


def test_bad_observations_name_the_field(runner, cotraining_datasets):
    buf = ReplayBuffer(cotraining_datasets["robot"])
    good = _observation(buf, _valid_step(buf), 1)
    cam = buf.cameras[0]

    def bad(**kw) -> str:
        fields = {"images": good.images, "ee_pose": good.ee_pose, "timestamp": good.timestamp} | kw
        return one_line(ObservationError, lambda: runner.predict(Observation(**fields)))

    assert "missing " + cam in bad(images={c: v for c, v in good.images.items() if c != cam})
    assert "unknown left_palm" in bad(images=good.images | {"left_palm_thumb": good.images[cam]})
    assert f"images['{cam}']: dtype float32" in bad(images=good.images | {cam: good.images[cam].astype(np.float32)})
    assert f"images['{cam}']: shape (224, 224)" in bad(images=good.images | {cam: good.images[cam][..., 0]})
    assert "ee_pose: shape (1, 8)" in bad(ee_pose=good.ee_pose[:, :8])
    assert "ee_pose: holds NaN" in bad(ee_pose=np.full((1, 9), np.nan))
    assert "ee_pose: a 6-D rotation is degenerate" in bad(ee_pose=np.zeros((1, 9)))
    assert "timestamp: nan is not finite" in bad(timestamp=float("nan"))


# ---- temporal ensembling ---------------------------------------------------------------------------------
def _chunk(t: float, x: float, hz: float, n: int = 4, angle: float = 0.0) -> ActionChunk:
    """A hand-made chunk at time t: every step at position (x, 0, 0), turned `angle` about z, joint x."""
    c, s = math.cos(angle), math.sin(angle)
    pose = np.tile(np.concatenate([[x, 0, 0], rot6d(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]))]), (n, 1))
    return ActionChunk(timestamp=t, timestamps=t + np.arange(1, n + 1) / hz, ee_pose=pose,
                       hand_joints=np.full((n, 1), x), relative=np.zeros((n, 10)), model_id="m")


def test_ensembling_weights_oldest_first_aligned_by_timestamp():
    hz, m = 10.0, 0.5
    ens = TemporalEnsembler(EnsembleConfig(chunks=2, coefficient=m), hz, sides=1)
    here = np.concatenate([[0.0, 0, 0], rot6d(np.eye(3))])
    a = ens.add(_chunk(0.0, 1.0, hz), here)  # steps for 0.1 .. 0.4
    assert np.array_equal(a.ensembled, [1, 1, 1, 1]) and np.allclose(a.ee_pose[:, 0], 1.0)
    # 0.1 s later (a timestamp a little off the tick still lands on it): steps 0.2 .. 0.5, three overlap.
    b = ens.add(_chunk(0.1002, 2.0, hz), here)
    w = weights(2, m)
    assert np.allclose(w, np.array([1, math.exp(-m)]) / (1 + math.exp(-m)))  # the oldest weighs most
    assert np.array_equal(b.ensembled, [2, 2, 2, 1])
    assert np.allclose(b.ee_pose[:3, 0], w @ [1.0, 2.0]) and b.ee_pose[3, 0] == 2.0
    assert np.allclose(b.hand_joints[:3, 0], w @ [1.0, 2.0])
    assert np.allclose(b.relative, relative_actions(b.ee_pose, b.hand_joints, here, 1))
    # K = 2: a third chunk is averaged with the second only.
    c = ens.add(_chunk(0.2, 4.0, hz), here)
    assert np.array_equal(c.ensembled, [2, 2, 2, 1]) and np.allclose(c.ee_pose[:3, 0], w @ [2.0, 4.0])
    # Rotations: the mean of +-30 degrees about z is no turn, and stays a rotation.
    ens.reset()
    ens.add(_chunk(1.0, 0.0, hz, angle=math.radians(30)), here)
    d = TemporalEnsembler(EnsembleConfig(chunks=2, coefficient=0.0), hz, 1)
    d.add(_chunk(1.0, 0.0, hz, angle=math.radians(30)), here)
    e = d.add(_chunk(1.1, 0.0, hz, angle=math.radians(-30)), here)
    assert np.allclose(e.ee_pose[:3, 3:], rot6d(np.eye(3)))
    # A timestamp that goes back (a new episode) starts afresh; K = 0 serves chunks as predicted.
    f = d.add(_chunk(0.5, 3.0, hz), here)
    assert np.array_equal(f.ensembled, [1, 1, 1, 1]) and np.allclose(f.ee_pose[:, 0], 3.0)
    off = TemporalEnsembler(EnsembleConfig(), hz, 1)
    g = _chunk(0.0, 5.0, hz)
    assert off.add(g, here) is g


# ---- the server, in another process ------------------------------------------------------------------------
@pytest.fixture
def short_dir():
    d = Path(tempfile.mkdtemp(prefix="dxp", dir="/tmp"))  # Unix socket paths must stay under ~100 bytes
    yield d
    shutil.rmtree(d, ignore_errors=True)


def test_serve_policy_answers_another_process_and_survives_bad_requests(runner, checkpoints, cotraining_datasets,
                                                                       short_dir):
    sock = short_dir / "p.sock"
    env = os.environ | {"PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "app", "serve-policy", "--checkpoint", str(checkpoints["diffusion"]),
                             "--socket", str(sock), "--ensemble", "3", "--threads", "1"],
                            cwd=REPO, env=env, text=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        line = wait_for_line(proc, "serving ", timeout=120)
        assert runner.model_id in line and str(sock) in line
        buf = ReplayBuffer(cotraining_datasets["robot"])
        t = _valid_step(buf)
        obs = _observation(buf, t, 2)
        with PolicyClient(sock) as client:
            info = client.info()
            assert (info["model_id"], info["cameras"], info["sides"], info["poses_needed"]) == \
                (runner.model_id, buf.cameras, 1, 2)
            chunk = client.predict(obs.images, obs.ee_pose, obs.timestamp)
            ta = info["horizon"]
            assert chunk.model_id == runner.model_id and chunk.ee_pose.shape == (ta, 9) and chunk.inference_s > 0
            assert chunk.relative.shape == (ta, buf.action_dim) and np.array_equal(chunk.ensembled, np.ones(ta))
            # A bad request: one line naming the field, and the same connection goes on.
            cam = buf.cameras[0]
            with pytest.raises(PolicyServerError, match=rf"images\['{cam}'\]: 10x10 px"):
                client.predict(obs.images | {cam: np.zeros((10, 10, 3), np.uint8)}, obs.ee_pose, obs.timestamp)
            with pytest.raises(PolicyServerError, match="not a request"):
                client.request({"type": "shutdown"})
            later = _observation(buf, t + 1, 2)
            again = client.predict(later.images, later.ee_pose, later.timestamp)  # one tick on: overlaps
            assert np.array_equal(again.ensembled, [2] * (ta - 1) + [1])
        # A client speaking garbage gets one error answer and is closed; an oversize one too, unread.
        for junk in (b"GET / HTTP/1.1\r\n\r\n", PREFIX.pack(MAGIC, 10, 1 << 40)):
            with socket.socket(socket.AF_UNIX) as raw:
                raw.connect(str(sock))
                raw.sendall(junk)
                header, _ = receive(raw, Limits(), idle_timeout_s=30)
                assert not header["ok"] and ("magic" in header["error"] or "exceeds" in header["error"])
                assert raw.recv(1) == b""  # closed by the server
        with PolicyClient(sock) as client:  # still serving
            assert client.predict(obs.images, obs.ee_pose, obs.timestamp).model_id == runner.model_id
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
        assert proc.returncode == 0, out
        assert "stopped after" in out and not sock.exists()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_server_over_tcp_turns_away_clients_beyond_its_limit_and_stops_with_one_connected(runner,
                                                                                         cotraining_datasets):
    buf = ReplayBuffer(cotraining_datasets["robot"])
    obs = _observation(buf, _valid_step(buf), 1)
    server = PolicyServer(runner, 0, max_clients=1).start()  # port 0: any free one
    try:
        port = server.address
        assert isinstance(port, int) and port > 0
        first = PolicyClient(port)
        assert first.info()["model_id"] == runner.model_id  # served: the one place is taken
        with socket.create_connection(("127.0.0.1", port), timeout=30) as second:
            header, _ = receive(second, Limits(), idle_timeout_s=30)
            assert not header["ok"] and "server busy: 1 clients" in header["error"]
        chunk = first.predict(obs.images, obs.ee_pose, obs.timestamp)
        assert chunk.ee_pose.shape == (runner.policy.config.horizon, 9)
    finally:
        server.stop()  # with `first` still connected: its thread is woken and joined
    assert first.sock.recv(1) == b""
    first.close()


def test_a_stale_socket_is_replaced_and_a_live_one_never_removed(short_dir):
    from trainer.infer.server import ServerError, _listen

    stale = short_dir / "stale.sock"
    dead = socket.socket(socket.AF_UNIX)
    dead.bind(str(stale))
    dead.close()  # a server that died: its file stays, nobody listens
    _listen(stale).close()
    live_path = short_dir / "live.sock"
    live = socket.socket(socket.AF_UNIX)
    live.bind(str(live_path))
    live.listen(0)
    waiting = []
    try:
        for _ in range(3):  # fill its backlog: a busy server, which a probe cannot connect to at once
            c = socket.socket(socket.AF_UNIX)
            c.setblocking(False)
            try:
                c.connect(str(live_path))
            except BlockingIOError:
                pass
            waiting.append(c)
        with pytest.raises(ServerError, match="another server is listening there"):
            _listen(live_path)
        assert live_path.exists()
        live.accept()[0].close()  # and it is still reachable
    finally:
        live.close()
        for c in waiting:
            c.close()


def test_wire_refuses_inconsistent_headers():
    a, b = socket.socketpair()
    with a, b:
        msg = encode({"type": "predict"}, {"x": np.zeros(3, np.float32)})
        head_len = struct.unpack_from("<I", msg, 4)[0]
        lying = msg[:16] + msg[16 : 16 + head_len].replace(b"[3]", b"[4]") + msg[16 + head_len:]
        a.sendall(lying + msg)
        with pytest.raises(ValueError, match="add up to 16 bytes, the payload has 12"):
            receive(b, Limits())
        header, arrays = receive(b, Limits())  # the stream stayed in step
        assert header["type"] == "predict" and arrays["x"].shape == (3,)


def test_serve_policy_errors_areone_line(tmp_path, capsys):
    p = argparse.ArgumentParser()
    add_arguments(p)
    assert main(p.parse_args(["--checkpoint", str(tmp_path / "none.pt"), "--socket", str(tmp_path / "s")])) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("dexwild: error: checkpoint") and "no such file" in err and "\n" not in err
    with pytest.raises(SystemExit):
        p.parse_args(["--checkpoint", "x", "--socket", "s", "--port", "1"])
