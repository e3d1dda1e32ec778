"""The co-training loop (trainer/train) and `dexwild train`, on datasets processed from simulated episodes:
the tiny policies train on CPU, resume is bit-exact, checkpoints survive a killed write, bad input is one line,
and torchrun runs it on 2 CPU processes (gloo)."""
from __future__ import annotations

import argparse
import csv
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
import yaml

from app.train import add_arguments, main
from tests.conftest import CONFIGS, REPO
from trainer.data import DataError, DatasetSpec
from trainer.train import (
    CheckpointError,
    TrainingError,
    list_checkpoints,
    load_checkpoint,
    load_train_config,
    train,
)
from trainer.train.checkpoint import checkpoint_path
from yamlconfig import ConfigError

TINY = CONFIGS / "train" / "tiny.yaml"
PYTHON = sys.executable


@pytest.fixture(scope="module")
def datasets(cotraining_datasets) -> dict[str, Path]:
    """robot-right and human-right datasets (tests/conftest.py)."""
    return cotraining_datasets


def _config(datasets, out: Path, **kw):
    """The shipped tiny config, on the test's datasets, quiet, no workers (fast to start)."""
    c = load_train_config(TINY)
    c.data.datasets = [DatasetSpec(datasets["robot"], weight=1), DatasetSpec(datasets["human"], weight=2)]
    c.data.num_workers = kw.pop("num_workers", 0)
    c.out, c.log_every, c.tensorboard = out, 1, kw.pop("tensorboard", False)
    c.cpu_threads = 1  # the test machines are small and shared: more threads only contend
    c.validation.every = kw.pop("validate_every", 0)
    for k, v in kw.items():
        obj = c
        *path, last = k.split("__")
        for p in path:
            obj = getattr(obj, p)
        setattr(obj, last, v)
    return c


def _quiet(_: str) -> None:
    pass


def _one_line(exc_type, fn) -> str:
    with pytest.raises(exc_type) as info:
        fn()
    msg = str(info.value)
    assert msg and "\n" not in msg
    return msg


def _rows(out: Path) -> list[dict[str, str]]:
    with open(out / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


# ---- training ----------------------------------------------------------------------------------------
def test_tiny_diffusion_trains_and_the_loss_falls(datasets, tmp_path):
    out = tmp_path / "run"
    s = train(_config(datasets, out, tensorboard=True, validate_every=30, checkpoint_every=30), max_steps=60, log=_quiet)
    assert (s.start_step, s.step, len(s.losses)) == (0, 60, 60)
    first, last = sum(s.losses[:5]) / 5, sum(s.losses[-5:]) / 5
    assert last < 0.75 * first, (first, last)
    assert [p.name for _, p in list_checkpoints(out)] == ["step-00000030.pt", "step-00000060.pt"]
    # Validation on the held-out episode of each dataset; the robot's chunk error in its own units.
    v = s.validation
    assert {"val/loss", "val/robot-right/loss", "val/human-right/loss"} <= set(v)
    assert 0 < v["val/robot-right/pos_err_m"] < 1 and 0 < v["val/robot-right/rot_err_deg"] <= 180
    assert 0 < v["val/robot-right/joint_err_rad"] < 3.2 and "val/human-right/pos_err_m" not in v
    rows = _rows(out)
    losses = [float(r["value"]) for r in rows if r["name"] == "train/loss"]
    assert losses == s.losses  # repr'd floats: exact
    assert {r["name"] for r in rows} >= {"train/lr", "train/samples_per_s", "train/grad_norm", "val/loss"}
    assert list((out / "tensorboard").glob("events.out.tfevents.*"))
    ckpt = load_checkpoint(s.last_checkpoint)
    assert ckpt["step"] == 60 and ckpt["policy"]["shapes"]["action_dim"] == 26
    assert [n["embodiment"] for n in ckpt["normalizers"]] == ["robot", "human"] and ckpt["robot_normalizer"] == 0


def test_tiny_act_trains(datasets, tmp_path):
    s = train(_config(datasets, tmp_path / "act", policy__kind="act", checkpoint_every=100), max_steps=30, log=_quiet)
    assert sum(s.losses[-5:]) < 0.8 * sum(s.losses[:5]), s.losses
    assert load_checkpoint(s.last_checkpoint)["policy"]["config"]["kind"] == "act"


@pytest.mark.parametrize("workers", [0, 1])
def test_resume_reproduces_the_loss_sequence_bit_for_bit(datasets, tmp_path, workers):
    def cfg(name):  # validation and checkpoints at steps that differ from the stop, to prove they change nothing
        return _config(datasets, tmp_path / name, num_workers=workers, validate_every=7, checkpoint_every=5)

    whole = train(cfg("whole"), max_steps=16, log=_quiet)
    part1 = train(cfg("parts"), max_steps=9, log=_quiet)
    part2 = train(cfg("parts"), max_steps=16, resume=True, log=_quiet)
    assert part2.start_step == 9 and part1.losses == whole.losses[:9]
    assert part2.losses == whole.losses[9:]  # float equality: bit for bit
    a, b = load_checkpoint(whole.last_checkpoint), load_checkpoint(part2.last_checkpoint)
    for key in ("model", "ema"):
        assert all(torch.equal(a[key][k], b[key][k]) for k in a[key]), key
    assert a["loader"] == b["loader"] and part2.validation == whole.validation
    # The metrics file tells one history: the resumed run dropped nothing and repeated nothing.
    steps = [int(r["step"]) for r in _rows(tmp_path / "parts") if r["name"] == "train/loss"]
    assert steps == list(range(1, 17))


def test_without_resume_an_existing_run_is_not_overwritten(datasets, tmp_path):
    c = _config(datasets, tmp_path / "run", checkpoint_every=2)
    train(c, max_steps=2, log=_quiet)
    msg = _one_line(TrainingError, lambda: train(c, max_steps=4, log=_quiet))
    assert "--resume" in msg and "step 2" in msg


def test_the_paper_config_holds_the_paper_defaults():
    c = load_train_config(CONFIGS / "train" / "spray_bottle.yaml")
    assert (c.steps, c.data.batch_size, c.data.action_horizon, c.data.image_size) == (70000, 256, 48, 224)
    o = c.optimizer
    assert (o.lr, o.betas, o.warmup_steps, o.schedule) == (3e-4, (0.95, 0.999), 2000, "cosine")
    assert [s.weight for s in c.data.datasets] == [1, 2] and c.policy.kind == "diffusion"
    assert c.policy.diffusion.down_dims == [256, 512, 1024] and c.policy.encoder.model == "vit_base_patch16_224"
    assert c.data.datasets[0].path.is_absolute() and c.out == REPO / "runs" / "spray_bottle"


# ---- robustness ---------------------------------------------------------------------------------------
def test_non_finite_loss_stops_naming_the_step_and_the_last_good_checkpoint(datasets, tmp_path):
    out = tmp_path / "run"
    train(_config(datasets, out, checkpoint_every=2, keep_checkpoints=5), max_steps=4, log=_quiet)
    # An absurd learning rate on resume: step 5's update blows the weights up (saved at step 5, which is
    # therefore not good), so step 6's loss is not finite.
    diverge = _config(datasets, out, checkpoint_every=1, keep_checkpoints=5, optimizer__lr=1e30,
                      optimizer__grad_clip_norm=None)
    msg = _one_line(TrainingError, lambda: train(diverge, resume=True, max_steps=20, log=_quiet))
    assert "at step 6" in msg and f"last good checkpoint: {checkpoint_path(out, 4)}" in msg, msg
    assert "step-00000005.pt holds the weights" in msg
    assert not checkpoint_path(out, 6).exists()


def test_a_killed_checkpoint_write_leaves_the_previous_one_loadable(datasets, tmp_path):
    out = tmp_path / "run"
    c = _config(datasets, out, checkpoint_every=3, keep_checkpoints=1)
    first = train(c, max_steps=3, log=_quiet)
    # A child writes the next checkpoint on a "slow disk" (its fsync waits) and is SIGKILLed mid-write.
    child = textwrap.dedent(f"""
        import os, sys, time, torch
        from pathlib import Path
        from trainer.train.checkpoint import save_checkpoint
        real_fsync = os.fsync
        def slow_fsync(fd):
            print("writing", flush=True); time.sleep(60); real_fsync(fd)
        os.fsync = slow_fsync
        save_checkpoint({{"model": {{"w": torch.zeros(1 << 20)}}, "policy": {{}}, "normalizers": []}},
                        Path({str(out)!r}), 6, keep=1)
    """)
    proc = subprocess.Popen([PYTHON, "-c", child], cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "writing"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(30)
    assert proc.returncode == -signal.SIGKILL
    assert (out / "checkpoints" / "step-00000006.pt.tmp").exists()
    assert list_checkpoints(out) == [(3, first.last_checkpoint)]
    assert load_checkpoint(first.last_checkpoint)["step"] == 3
    said = []
    resumed = train(c, resume=True, max_steps=4, log=said.append)
    assert resumed.start_step == 3 and not (out / "checkpoints" / "step-00000006.pt.tmp").exists()
    assert any("did not finish" in s for s in said)


def test_truncated_and_foreign_checkpoints_are_one_line(datasets, tmp_path):
    out = tmp_path / "run"
    c = _config(datasets, out, checkpoint_every=2)
    s = train(c, max_steps=2, log=_quiet)
    data = s.last_checkpoint.read_bytes()
    truncated = checkpoint_path(out, 4)
    truncated.write_bytes(data[: len(data) // 2])
    msg = _one_line(CheckpointError, lambda: train(c, resume=True, max_steps=6, log=_quiet))
    assert str(truncated) in msg and "truncated" in msg
    truncated.unlink()
    foreign = checkpoint_path(out, 5)
    torch.save({"state_dict": {"w": torch.zeros(3)}}, foreign)  # e.g. a timm or Lightning file
    msg = _one_line(CheckpointError, lambda: load_checkpoint(foreign))
    assert "not a dexwild training checkpoint" in msg
    foreign.unlink()
    # A checkpoint of another policy (ACT vs diffusion) is refused before its weights are loaded.
    other = _config(datasets, out, checkpoint_every=2, policy__kind="act")
    assert "another policy" in _one_line(TrainingError, lambda: train(other, resume=True, max_steps=4, log=_quiet))
    assert "no such file" in _one_line(CheckpointError, lambda: load_checkpoint(tmp_path / "nothing.pt"))


def test_bad_paths_and_configs_are_one_line(datasets, tmp_path, capsys):
    c = _config(datasets, tmp_path / "run")
    c.data.datasets[1].path = tmp_path / "no-such.zarr"
    assert "no-such.zarr" in _one_line(DataError, lambda: train(c, max_steps=2, log=_quiet))
    # `dexwild train` on the shipped tiny config, whose datasets do not exist here.
    p = argparse.ArgumentParser()
    add_arguments(p)
    if not (REPO / "server-store" / "datasets" / "robot-right.zarr").exists():
        assert main(p.parse_args(["--config", str(TINY), "--out", str(tmp_path / "cli")])) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("dexwild: error:") and "robot-right.zarr" in err and "\n" not in err
    bad = tmp_path / "bad.yaml"
    text = TINY.read_text().replace("horizon: 16                     # = data.action_horizon", "horizon: 8")
    bad.write_text(text)
    msg = _one_line(ConfigError, lambda: load_train_config(bad))
    assert "policy.horizon" in msg and "action_horizon" in msg
    bad.write_text(TINY.read_text().replace("steps: 200", "steps: 0"))
    assert "steps" in _one_line(ConfigError, lambda: load_train_config(bad))


# ---- DDP ----------------------------------------------------------------------------------------------
def test_torchrun_two_cpu_processes_train_and_rank0_writes_one_checkpoint(datasets, tmp_path):
    torchrun = shutil.which("torchrun", path=str(Path(PYTHON).parent)) or shutil.which("torchrun")
    if torchrun is None:
        pytest.skip("torchrun is not installed next to this python")
    raw = yaml.safe_load(TINY.read_text())
    raw["data"]["datasets"] = [{"path": str(datasets["robot"]), "weight": 1}, {"path": str(datasets["human"]), "weight": 2}]
    raw["data"]["num_workers"] = 0
    raw.update(out=str(tmp_path / "ddp"), log_every=1, checkpoint_every=100, tensorboard=False)
    raw["validation"]["every"] = 0
    cfg = tmp_path / "ddp.yaml"
    cfg.write_text(yaml.safe_dump(raw))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run([torchrun, "--standalone", "--nproc_per_node", "2", "-m", "app.train", "--config", str(cfg),
                        "--max-steps", "3"], cwd=REPO, env=env, capture_output=True, text=True, timeout=100, check=False)
    assert r.returncode == 0, r.stderr[-3000:]
    assert [s for s, _ in list_checkpoints(tmp_path / "ddp")] == [3]
    ckpt = load_checkpoint(checkpoint_path(tmp_path / "ddp", 3))
    assert ckpt["world_size"] == 2 and len(ckpt["rng"]) == 2
    assert not torch.equal(ckpt["rng"][0]["torch"], ckpt["rng"][1]["torch"])  # each rank its own noise
    steps = [int(row["step"]) for row in _rows(tmp_path / "ddp") if row["name"] == "train/loss"]
    assert steps == [1, 2, 3]  # one writer: rank 0
    assert r.stdout.count('"step": 3') == 1  # one summary line, rank 0's
