"""`make demo`: record simulated episodes headless, then show what landed on disk."""
from __future__ import annotations

from pathlib import Path

from app.config import load_rig_config
from app.headless import run_headless
from app.report import episode_files_table
from recorder.store import EpisodeStore


def run_demo(config: Path, data_root: Path, episodes: int, duration_s: float) -> int:
    rig = load_rig_config(config, data_root.resolve())
    print(f"Recording {episodes} simulated episodes of {duration_s:g} s with {config.name} into {rig.data_root}")
    before = {e.manifest.episode_id for e in EpisodeStore(rig.data_root).episodes()}
    code = run_headless(rig, episodes, duration_s, read_stdin=False)
    new = [e for e in EpisodeStore(rig.data_root).episodes() if e.manifest.episode_id not in before]
    print()
    print(episode_files_table(new))
    return code
