"""The co-training loop (trainer/train) and `dexwild train`, on datasets processed from simulated episodes:
the tiny policies train on CPU, resume is bit-exact, checkpoints survive a killed write, bad input is one line,
and torchrun runs it on 2 CPU processes (gloo)."""
from __future__ import annotations

import argparse
import csv
import multiprocessing
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml

from app.train import add_arguments, main
from tests.conftest import CONFIGS, REPO
from tests.helpers import one_line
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
    # A validation here proves its metrics exist and that it leaves training untouched, not how good
    # they are: one held-out batch per dataset and 4 DDIM steps (not 4 and 16) make it about twice as fast.
    c.validation.max_batches = 1
    c.policy.diffusion.eval_steps = 4
    for k, v in kw.items():
        obj = c
        *path, last = k.split("__")
        for p in path:
            obj = getattr(obj, p)
        setattr(obj, last, v)
    return c


def _quiet(_: str) -> None:
    pass


def _rows(out: Path) -> list[dict[str, str]]:
    with open(out / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def _trained_config(datasets, out: Path, **kw):
    """The config of the `trained` run (and of runs resumed from a copy of it: the same held-out split)."""
    return _config(datasets, out, **{"validate_every": 20, "checkpoint_every": 20, **kw})


@pytest.fixture(scope="module")
def trained(datasets, tmp_path_factory):
    """One 40-step diffusion run (validated and checkpointed at 20 and 40, with TensorBoard), read by several
    tests; those that go on training from it work on a copy (`_copy_of_trained`)."""
    out = tmp_path_factory.mktemp("trained") / "run"
    return train(_trained_config(datasets, out, tensorboard=True), max_steps=40, log=_quiet)


def _copy_of_trained(trained, tmp_path: Path) -> Path:
    out = tmp_path / "run"
    shutil.copytree(trained.out, out)
    return out


# ---- training ----------------------------------------------------------------------------------------
def test_tiny_diffusion_trains_and_the_loss_falls(trained):
    s, out = trained, trained.out
    assert (s.start_step, s.step, len(s.losses)) == (0, 40, 40)
    first, last = sum(s.losses[:5]) / 5, sum(s.losses[-5:]) / 5
    assert last < 0.75 * first, (first, last)
    assert [p.name for _, p in list_checkpoints(out)] == ["step-00000020.pt", "step-00000040.pt"]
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
    assert ckpt["step"] == 40 and ckpt["policy"]["shapes"]["action_dim"] == 26
    assert [n["embodiment"] for n in ckpt["normalizers"]] == ["robot", "human"] and ckpt["robot_normalizer"] == 0


def test_tiny_act_trains(datasets, tmp_path):
    s = train(_config(datasets, tmp_path / "act", policy__kind="act", checkpoint_every=100), max_steps=15, log=_quiet)
    assert sum(s.losses[-5:]) < 0.8 * sum(s.losses[:5]), s.losses
    assert load_checkpoint(s.last_checkpoint)["policy"]["config"]["kind"] == "act"


@pytest.mark.parametrize("workers", [0, 1])
def test_resume_reproduces_the_loss_sequence_bit_for_bit(datasets, tmp_path, workers):
    def cfg(name):  # validation and checkpoints at steps that differ from the stop, to prove they change nothing:
        # validated at 4 and 8, checkpointed at 3, 6 and 9, stopped (and resumed) at 5, stopped at 10
        return _config(datasets, tmp_path / name, num_workers=workers, validate_every=4, checkpoint_every=3)

    whole = train(cfg("whole"), max_steps=10, log=_quiet)
    part1 = train(cfg("parts"), max_steps=5, log=_quiet)
    part2 = train(cfg("parts"), max_steps=10, resume=True, log=_quiet)
    assert part2.start_step == 5 and part1.losses == whole.losses[:5]
    assert part2.losses == whole.losses[5:]  # float equality: bit for bit
    a, b = load_checkpoint(whole.last_checkpoint), load_checkpoint(part2.last_checkpoint)
    for key in ("model", "ema"):
        assert all(torch.equal(a[key][k], b[key][k]) for k in a[key]), key
    assert a["loader"] == b["loader"] and part2.validation == whole.validation
    # The metrics file tells one history: the resumed run dropped nothing and repeated nothing.
    steps = [int(r["step"]) for r in _rows(tmp_path / "parts") if r["name"] == "train/loss"]
    assert steps == list(range(1, 11))


def test_without_resume_an_existing_run_is_not_overwritten(datasets, trained):
    c = _trained_config(datasets, trained.out)  # refused before anything is written: the shared run stays as it is
    msg = one_line(TrainingError, lambda: train(c, max_steps=44, log=_quiet))
    assert "--resume" in msg and "step 40" in msg


def test_the_paper_config_holds_the_paper_defaults():
    c = load_train_config(CONFIGS / "train" / "spray_bottle.yaml")
    assert (c.steps, c.data.batch_size, c.data.action_horizon, c.data.image_size) == (70000, 256, 48, 224)
    o = c.optimizer
    assert (o.lr, o.betas, o.warmup_steps, o.schedule) == (3e-4, (0.95, 0.999), 2000, "cosine")
    assert [s.weight for s in c.data.datasets] == [1, 2] and c.policy.kind == "diffusion"
    assert c.policy.diffusion.down_dims == [256, 512, 1024] and c.policy.encoder.model == "vit_base_patch16_224"
    assert c.data.datasets[0].path.is_absolute() and c.out == REPO / "runs" / "spray_bottle"


# ---- robustness ---------------------------------------------------------------------------------------
def test_non_finite_loss_stops_naming_the_step_and_the_last_good_checkpoint(datasets, trained, tmp_path):
    out = _copy_of_trained(trained, tmp_path)  # checkpoints at steps 20 and 40
    # An absurd learning rate on resume: step 41's update blows the weights up (saved at step 41, which is
    # therefore not good), so step 42's loss is not finite.
    diverge = _trained_config(datasets, out, checkpoint_every=1, keep_checkpoints=5, optimizer__lr=1e30,
                              optimizer__grad_clip_norm=None)
    msg = one_line(TrainingError, lambda: train(diverge, resume=True, max_steps=60, log=_quiet))
    assert "at step 42" in msg and f"last good checkpoint: {checkpoint_path(out, 40)}" in msg, msg
    assert "step-00000041.pt holds the weights" in msg
    assert not checkpoint_path(out, 42).exists()


def _write_and_get_killed(out: Path, step: int, ready) -> None:
    """In a forked child: write checkpoint `step` on a "slow disk" (its fsync waits until the parent kills it)."""
    from trainer.train.checkpoint import save_checkpoint

    real_fsync = os.fsync

    def slow_fsync(fd):
        ready.set()
        time.sleep(60)
        real_fsync(fd)

    torch.set_num_threads(1)  # off the parent's OpenMP pool, which a forked child cannot use
    os.fsync = slow_fsync
    save_checkpoint({"model": {"w": torch.zeros(1 << 20)}, "policy": {}, "normalizers": []}, out, step, keep=1)


def test_a_killed_checkpoint_write_leaves_the_previous_one_loadable(datasets, trained, tmp_path):
    out = _copy_of_trained(trained, tmp_path)
    before = list_checkpoints(out)
    assert [s for s, _ in before] == [20, 40]
    # A child writes the next checkpoint on a "slow disk" and is SIGKILLed mid-write. Forked, not started
    # anew: it has torch and the checkpoint code already (a fresh interpreter spends 5-15 s importing them).
    ctx = multiprocessing.get_context("fork")
    ready = ctx.Event()
    proc = ctx.Process(target=_write_and_get_killed, args=(out, 60, ready))
    proc.start()
    try:
        assert ready.wait(60), "the child never reached its fsync"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.join(30)
    assert proc.exitcode == -signal.SIGKILL
    assert (out / "checkpoints" / "step-00000060.pt.tmp").exists()
    assert list_checkpoints(out) == before
    assert load_checkpoint(before[-1][1])["step"] == 40
    said = []
    resumed = train(_trained_config(datasets, out, keep_checkpoints=1), resume=True, max_steps=41, log=said.append)
    assert resumed.start_step == 40 and not (out / "checkpoints" / "step-00000060.pt.tmp").exists()
    assert any("did not finish" in s for s in said)


def test_truncated_and_foreign_checkpoints_areone_line(datasets, trained, tmp_path):
    out = _copy_of_trained(trained, tmp_path)
    c = _trained_config(datasets, out)
    data = trained.last_checkpoint.read_bytes()
    truncated = checkpoint_path(out, 44)
    truncated.write_bytes(data[: len(data) // 2])
    msg = one_line(CheckpointError, lambda: train(c, resume=True, max_steps=46, log=_quiet))
    assert str(truncated) in msg and "truncated" in msg
    truncated.unlink()
    foreign = checkpoint_path(out, 45)
    torch.save({"state_dict": {"w": torch.zeros(3)}}, foreign)  # e.g. a timm or Lightning file
    msg = one_line(CheckpointError, lambda: load_checkpoint(foreign))
    assert "not a dexwild training checkpoint" in msg
    foreign.unlink()
    # A checkpoint of another policy (ACT vs diffusion) is refused before its weights are loaded.
    other = _trained_config(datasets, out, policy__kind="act")
    assert "another policy" in one_line(TrainingError, lambda: train(other, resume=True, max_steps=44, log=_quiet))
    assert "no such file" in one_line(CheckpointError, lambda: load_checkpoint(tmp_path / "nothing.pt"))


def test_bad_paths_and_configs_areone_line(datasets, tmp_path, capsys):
    c = _config(datasets, tmp_path / "run")
    c.data.datasets[1].path = tmp_path / "no-such.zarr"
    assert "no-such.zarr" in one_line(DataError, lambda: train(c, max_steps=2, log=_quiet))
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
    msg = one_line(ConfigError, lambda: load_train_config(bad))
    assert "policy.horizon" in msg and "action_horizon" in msg
    bad.write_text(TINY.read_text().replace("steps: 200", "steps: 0"))
    assert "steps" in one_line(ConfigError, lambda: load_train_config(bad))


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
                        "--max-steps", "1"], cwd=REPO, env=env, capture_output=True, text=True, timeout=100, check=False)
    assert r.returncode == 0, r.stderr[-3000:]
    assert [s for s, _ in list_checkpoints(tmp_path / "ddp")] == [1]
    ckpt = load_checkpoint(checkpoint_path(tmp_path / "ddp", 1))
    assert ckpt["world_size"] == 2 and len(ckpt["rng"]) == 2
    assert not torch.equal(ckpt["rng"][0]["torch"], ckpt["rng"][1]["torch"])  # each rank its own noise
    steps = [int(row["step"]) for row in _rows(tmp_path / "ddp") if row["name"] == "train/loss"]
    assert steps == [1]  # one writer: rank 0 (two would log step 1 twice); one step is all it takes to show it
    assert r.stdout.count('"step": 1,') == 1  # one summary line, rank 0's
