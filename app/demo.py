"""`make demo`: record simulated episodes headless, then show what landed on disk."""
from __future__ import annotations

import os
from pathlib import Path

from app.config import load_rig_config
from app.headless import run_headless
from app.report import episode_files_table
from recorder.store import EpisodeStore


def run_demo(config: Path, data_root: Path, store: Path, episodes: int, duration_s: float) -> int:
    rig = load_rig_config(config, data_root.resolve())
    print(f"Recording {episodes} simulated episodes of {duration_s:g} s with {config.name} into {rig.data_root}")
    before = {e.manifest.episode_id for e in EpisodeStore(rig.data_root).episodes()}
    code = run_headless(rig, episodes, duration_s, read_stdin=False)
    new = [e for e in EpisodeStore(rig.data_root).episodes() if e.manifest.episode_id not in before]
    print()
    print(episode_files_table(new))
    if code:
        return code
    print(f"\nImporting into the store {store} (sha256 verified) and processing with Ray")
    from app.report import process_summary
    from trainer.process.config import ProcessConfig
    from trainer.process.runner import process_store
    from trainer.store import RawStore

    imported = RawStore(store).import_recorder_data(rig.data_root)
    print(f"imported {len(imported.imported)}, already there {len(imported.already_there)}, failed {len(imported.failed)}")
    summary = process_store(store, ProcessConfig(), workers=min(2, os.cpu_count() or 1))
    print(process_summary(summary))
    return 0
