"""Shared helpers: real episode files, read back with the official mcap reader."""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

REPO = Path(__file__).resolve().parent.parent
CONFIGS = REPO / "configs"
SHARED = REPO.parent / "shared"
# The workspace's reference files (URDFs, the wrist cube) sit beside the project, not in it: a user's
# clone has none, so tests that compare against them skip there, saying why.
needs_shared = pytest.mark.skipif(
    not (SHARED / "reference").is_dir(), reason=f"reference files not available ({SHARED / 'reference'} is absent)"
)

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

# Fixtures shared by several modules: the upload tests' (live ingest server, episode, proxy) and the
# Xvfb window harness's (start_gui).
pytest_plugins = ["tests.upload_fixtures", "tests.xvfb_gui"]


def official_messages(path: Path):
    """(topic, log_time, publish_time, decoded) via the official mcap reader, in file order.

    Protobuf messages are decoded by mcap-protobuf-support's decoder, JSON ones with json.loads."""
    factory = DecoderFactory()
    decoders: dict[int, object] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.message_encoding == "json":
                decoded = json.loads(message.data)
            else:
                if channel.id not in decoders:
                    decoders[channel.id] = factory.decoder_for(channel.message_encoding, schema)
                decoded = decoders[channel.id](message.data)
            yield channel.topic, message.log_time, message.publish_time, decoded


def official_summary(path: Path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    counts = summary.statistics.channel_message_counts
    topics = {ch.topic: counts.get(cid, 0) for cid, ch in summary.channels.items()}
    return topics, metadata, summary


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture(scope="session")
def cotraining_datasets(tmp_path_factory) -> dict[str, Path]:
    """human-right and robot-right training datasets (zarr): 2 simulated episodes of 3 s each per
    rig (~90 steps an episode), processed as `dexwild process` does; shared, read-only, by the
    co-training tests (copy one before changing it)."""
    from app.config import load_rig_config
    from app.wiring import simulate_rig
    from trainer.process.config import ProcessConfig
    from trainer.process.runner import process_store
    from trainer.store import RawStore

    root = tmp_path_factory.mktemp("cotraining")
    for config in ("sim-single.yaml", "sim-robot.yaml"):
        simulate_rig(load_rig_config(CONFIGS / config, root / "recorded"), 2, 3.0)
    RawStore(root / "store").import_recorder_data(root / "recorded")
    summary = process_store(root / "store", ProcessConfig(), workers=0, progress=False)
    assert len(summary.kept) == 4, summary.rejected
    d = root / "store" / "datasets"
    return {"human": d / "human-right.zarr", "robot": d / "robot-right.zarr"}


@dataclass(frozen=True)
class ProcessedStore:
    recorded: Path  # the recorder data folder the store imported
    store: Path  # the raw store, processed (datasets, work cache, report)
    summary: Any  # trainer.process.runner.ProcessSummary of that run
    config: Any  # the ProcessConfig it ran with


def _simulate(root: Path, config: str, episodes: int, seconds: float, **sim) -> None:
    from app.config import load_rig_config
    from app.wiring import simulate_rig

    rig = load_rig_config(CONFIGS / config, root)
    for k, v in sim.items():
        setattr(rig.simulation, k, v)
    simulate_rig(rig, episodes, seconds)


def _add_bad_files(store: Path) -> None:
    """A truncated, an empty and a garbage episode, each with a manifest that matches its bytes."""
    from contract.manifest import read_manifest, write_manifest
    from trainer.store import RawStore, sha256_file

    good = RawStore(store).episodes()[0]
    folder = good.path.parent
    data = good.path.read_bytes()
    for name, content in (("trunc-001", data[: len(data) // 3]), ("empty-001", b""), ("junk-001", b"\x89junk" * 999)):
        f = folder / f"{name}.mcap"
        f.write_bytes(content)
        m = read_manifest(good.path.with_suffix(".json"))
        m.episode_id, m.file, m.sha256, m.bytes = name, f.name, sha256_file(f), len(content)
        write_manifest(f.with_suffix(".json"), m)


@pytest.fixture(scope="session")
def processed_store(tmp_path_factory) -> ProcessedStore:
    """One raw store processed serially as `dexwild process` does, shared read-only by the pipeline and
    report tests (copy it with shutil.copytree before changing it; simulating and processing it once
    instead of once per module saves half a minute). It holds 2 human episodes of 4 s with short
    occlusions (15% of the time: some steps are gap-filled; stamps jittered by default), 1 mostly occluded
    human one of 3 s (rejected), 2 robot episodes of 3 s, and a truncated, an empty and a garbage file
    (rejected as corrupt): 8 episodes, 4 kept."""
    from trainer.process.config import ProcessConfig
    from trainer.process.runner import process_store
    from trainer.store import RawStore

    recorded = tmp_path_factory.mktemp("recorded")
    _simulate(recorded, "sim-single.yaml", 2, 4.0, occlusion_share=0.15, seed=2)
    _simulate(recorded, "sim-single.yaml", 1, 3.0, occlusion_share=0.7, seed=5)
    _simulate(recorded, "sim-robot.yaml", 2, 3.0)
    store = tmp_path_factory.mktemp("store")
    report = RawStore(store).import_recorder_data(recorded)
    assert len(report.imported) == 5 and not report.failed
    _add_bad_files(store)
    config = ProcessConfig()
    summary = process_store(store, config, workers=0, progress=False)
    assert len(summary.kept) == 4 and len(summary.outcomes) == 8, summary.rejected
    return ProcessedStore(recorded, store, summary, config)
