"""`dexwild process`: every raw episode of a store, in parallel with Ray, incrementally.

Per episode the work is cached under `<store>/work/<config fingerprint>/<episode_id>.{json,npz}`,
keyed by the episode's sha256: a rerun with the same config skips it. One failing episode is
reported as rejected and never stops the batch. Datasets and the report are rebuilt every run
from the cache, each a new build that the dataset's link then names (`write_dataset`; a training
run keeps reading the build it opened: trainer/process/dataset_builds.py); a build holds every episode's per-step
arrays but only one episode's palm frames at a time, read from the cache as they are written, so
its memory does not grow with the store's images. A dataset that no kept episode fills any more
(its last ones deleted) is removed. Workers write their results to the store
themselves, so on a cluster the store must be on storage every node sees.
"""
from __future__ import annotations

import hashlib
import json
import logging
import sys
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from contract.manifest import sha256_file
from contract.names import inside
from contract.reader import EpisodeReadError
from trainer.process import fidelity
from trainer.process.cache_marks import CRASHED, DAMAGED, WORK
from trainer.process.config import ProcessConfig
from trainer.process.dataset import Dataset, DatasetSummary, dataset_name, write_dataset
from trainer.process.dataset_builds import remove_stale
from trainer.process.episode import KEPT, REJECTED, EpisodeOutcome, process_episode
from trainer.store import RawEpisode, RawStore

log = logging.getLogger(__name__)
DATASETS, REPORT = "datasets", "report"
# Bumped when what a cached record holds changes (2: truth figures with counts, <id>.truth.npz),
# so a rerun reprocesses episodes cached by an older version instead of mixing record layouts.
CACHE_VERSION = 2
TRUTH_SUFFIX = ".truth.npz"  # the truth at an episode's policy steps (fidelity.episode_truth)


@dataclass
class ProcessSummary:
    outcomes: dict[str, dict[str, Any]]  # episode id -> status, reasons, stats, truth (fidelity.py schema)
    datasets: list[DatasetSummary]
    report: Path | None
    processed: int  # episodes processed this run (the rest came from the cache)
    skipped: int
    invalid_manifests: list[str] = field(default_factory=list)  # "path: reason", not processed

    @property
    def kept(self) -> list[str]:
        return [k for k, v in self.outcomes.items() if v["status"] == KEPT]

    @property
    def rejected(self) -> dict[str, list[str]]:
        return {k: v["reasons"] for k, v in self.outcomes.items() if v["status"] == REJECTED}


def _cache_file(work: Path, episode_id: str, suffix: str) -> Path:
    """`<work>/<episode_id><suffix>`; the id was checked when its manifest was read, and again here."""
    return inside(work, f"{episode_id}{suffix}")


def _save(work: Path, sha256: str, out: EpisodeOutcome, truth_errors: dict,
          truth_arrays: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
    record = {"episode_id": out.episode_id, "sha256": sha256, "status": out.status, "reasons": out.reasons,
              "stats": out.stats, "truth": truth_errors, "cache_version": CACHE_VERSION}
    truth_file = _cache_file(work, out.episode_id, TRUTH_SUFFIX)
    if truth_arrays:
        tmp = _cache_file(work, out.episode_id, TRUTH_SUFFIX + ".tmp")
        with open(tmp, "wb") as f:
            np.savez(f, **truth_arrays)
        tmp.replace(truth_file)
    else:
        truth_file.unlink(missing_ok=True)  # from an earlier run of a file that changed since
    if out.status == KEPT:
        arrays = dict(out.arrays)
        for cam, (data, offsets) in out.images.items():
            arrays[f"img:{cam}:data"], arrays[f"img:{cam}:offsets"] = data, offsets
        tmp = _cache_file(work, out.episode_id, ".npz.tmp")
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
        tmp.replace(_cache_file(work, out.episode_id, ".npz"))
    tmp = _cache_file(work, out.episode_id, ".json.tmp")
    tmp.write_text(json.dumps(record, indent=1, default=float))
    tmp.replace(_cache_file(work, out.episode_id, ".json"))  # last: its presence means the episode is done
    return record


def _damaged(path: Path, sha256: str) -> str | None:
    """Why the stored file is not the one that was imported (None when it is): damage after import
    (a bad disk, a stray edit) must be refused here, before it reaches the training data."""
    try:
        got = sha256_file(path)
    except OSError as e:
        return f"stored file unreadable: {e.strerror or e}"
    if got != sha256:
        return (f"stored file damaged since import: sha256 {got[:12]} does not match its manifest "
                f"({sha256[:12]}); import the episode again from the recorder")
    return None


def run_one(path: str, episode_id: str, sha256: str, config: ProcessConfig, work: str) -> dict[str, Any]:
    """Verify, process and cache one episode; the unit of work a Ray worker runs."""
    work_dir = Path(work)
    damage = _damaged(Path(path), sha256)
    if damage is not None:
        # Cached under no valid checksum, so a repaired file is processed on the next run.
        return _save(work_dir, DAMAGED, EpisodeOutcome(episode_id, REJECTED, [damage]), {})
    try:
        out = process_episode(Path(path), config)
        out.episode_id = episode_id  # the store's name for it, whatever the file says
        errors, arrays = {}, {}
        if out.tracks or out.status == KEPT:
            try:  # simulated truth, beside the pipeline (which never reads it)
                errors, arrays = fidelity.episode_truth(Path(path), out, config)
            except EpisodeReadError:
                pass
    except Exception as e:  # a bug or a surprise in one episode must not stop the others
        log.error("%s: %s", path, traceback.format_exc())
        out = EpisodeOutcome(episode_id, REJECTED, [f"processing failed: {type(e).__name__}: {e}"])
        errors, arrays = {}, {}
    return _save(work_dir, sha256, out, errors, arrays)


def _ray_task(*args: Any) -> dict[str, Any]:
    """run_one in a Ray worker: one OpenCV thread, since Ray already runs one task per core."""
    import cv2

    cv2.setNumThreads(1)
    return run_one(*args)


def _load(work: Path, episode_id: str) -> EpisodeOutcome:
    """A cached episode's record and per-step arrays; its frames stay in the cache (_cached_images)."""
    record = json.loads(_cache_file(work, episode_id, ".json").read_text())
    out = EpisodeOutcome(record["episode_id"], record["status"], record["reasons"], record["stats"])
    if out.status == KEPT:
        with np.load(_cache_file(work, episode_id, ".npz")) as z:
            out.arrays = {k: z[k] for k in z.files if not k.startswith("img:")}
    return out


def _cached_images(work: Path) -> Callable[[EpisodeOutcome, str], tuple[np.ndarray, np.ndarray]]:
    """write_dataset's image source: one camera's frames of one episode, read from the cache as the
    dataset writer reaches them (all of them at once would be the whole dataset's images in memory)."""
    def images(outcome: EpisodeOutcome, camera: str) -> tuple[np.ndarray, np.ndarray]:
        with np.load(_cache_file(work, outcome.episode_id, ".npz")) as z:
            return z[f"img:{camera}:data"], z[f"img:{camera}:offsets"]
    return images


def _cached(work: Path, ep: RawEpisode) -> dict[str, Any] | None:
    f = _cache_file(work, ep.episode_id, ".json")
    if not f.exists():
        return None
    try:
        record = json.loads(f.read_text())
    except ValueError:
        return None
    fresh = record.get("sha256") == ep.manifest.sha256 and record.get("cache_version") == CACHE_VERSION
    return record if fresh else None


def _load_truth(work: Path, episode_id: str) -> dict[str, np.ndarray]:
    f = _cache_file(work, episode_id, TRUTH_SUFFIX)
    if not f.exists():
        return {}
    with np.load(f) as z:
        return {k: z[k] for k in z.files}


def _add_fidelity(work: Path, datasets: list[DatasetSummary], records: dict[str, dict[str, Any]], config: ProcessConfig) -> None:
    """Each dataset as written against the truth of its episodes: into the episode records
    (record["truth"]["dataset" | "retarget"]) and the dataset's summary (pooled)."""
    for ds in datasets:
        ids = Dataset(ds.path).attrs["episode_ids"]
        per_episode, pooled = fidelity.dataset_fidelity(ds.path, {e: _load_truth(work, e) for e in ids}, config)
        for eid, figures in per_episode.items():
            records[eid].setdefault("truth", {}).update(figures)
        ds.truth = pooled


def init_ray(workers: int, ray_address: str | None) -> None:
    """Ray for the runs of this process, once (a watcher starts it before installing its signal
    handlers, since ray.init installs its own for SIGTERM)."""
    import ray

    if not ray.is_initialized():
        if ray_address:
            ray.init(address=ray_address, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)


def _run_parallel(todo: list[RawEpisode], config: ProcessConfig, work: Path, workers: int, ray_address: str | None,
                  tick: Callable[[], None], task_fn: Callable[..., dict[str, Any]] = _ray_task) -> list[dict]:
    """Each episode a Ray task. A worker that dies on an episode (a segfault in a native library, the
    OOM killer) rejects that episode for this run, uncached so the next run tries it again; the
    others go on, so one bad file never blocks the datasets of all."""
    import ray
    from ray.exceptions import RayError

    init_ray(workers, ray_address)
    task = ray.remote(num_cpus=1, max_retries=0)(task_fn)  # a crash is retried by the next run
    pending = {task.remote(str(e.path), e.episode_id, e.manifest.sha256, config, str(work)): e for e in todo}
    results = []
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        episode = pending.pop(done[0])
        try:
            results.append(ray.get(done[0]))
        except RayError as e:
            reason = f"processing crashed ({type(e).__name__}: {_first_line(e)}); tried again on the next run"
            log.error("%s: %s", episode.path, reason)
            results.append(_save(work, CRASHED, EpisodeOutcome(episode.episode_id, REJECTED, [reason]), {}))
        tick()
    return results


def _first_line(e: BaseException) -> str:
    lines = [line.strip() for line in str(e).splitlines() if line.strip()]
    return lines[0][:200] if lines else "no message"


def build_datasets(out_dir: Path, work: Path, records: dict[str, dict[str, Any]], config: ProcessConfig
                   ) -> list[DatasetSummary]:
    """One dataset per embodiment and set of hands, from the cached kept episodes of `records`;
    stale datasets removed; each episode's record and each summary get their fidelity figures."""
    groups: dict[tuple[str, tuple[str, ...]], list[EpisodeOutcome]] = {}
    for eid, r in records.items():
        if r["status"] == KEPT:
            key = (r["stats"]["embodiment"], tuple(r["stats"]["sides"]))
            groups.setdefault(key, []).append(_load(work, eid))
    out_dir.mkdir(parents=True, exist_ok=True)
    datasets = [
        write_dataset(out_dir / f"{dataset_name(emb, list(sides))}.zarr", outs, config, {"config_fingerprint": work.name},
                      images=_cached_images(work), frames_key=_frames_key(records, outs))
        for (emb, sides), outs in sorted(groups.items())
    ]
    _drop_stale(out_dir, datasets)
    _add_fidelity(work, datasets, records, config)
    return datasets


def _frames_key(records: dict[str, dict[str, Any]], outcomes: list[EpisodeOutcome]) -> str:
    """What names a dataset's frames: its episodes and the sha256 of the file each was cached from
    (the cache folder, named by the config's fingerprint, is in the dataset's attributes too)."""
    ids = sorted(o.episode_id for o in outcomes)
    return hashlib.sha256(json.dumps([CACHE_VERSION, [[e, records[e]["sha256"]] for e in ids]]).encode()).hexdigest()


def _drop_stale(out_dir: Path, written: list[DatasetSummary]) -> None:
    """Datasets this run did not write (no kept episode of theirs is left in the raw store) and side
    names left by a killed run: derived data, so removed rather than left out of date."""
    for name, held in remove_stale(out_dir, {d.path.name for d in written}).items():
        log.info("%s: %d old build(s) kept while a reader holds them", name, held)


def process_store(
    store_root: Path,
    config: ProcessConfig,
    workers: int = 0,
    ray_address: str | None = None,
    progress: bool = True,
) -> ProcessSummary:
    """workers=0: in this process, one after another; workers>=1 (or a Ray address): with Ray."""
    from tqdm import tqdm

    store = RawStore(store_root)
    episodes = store.episodes()
    work = Path(store_root) / WORK / config.episode_fingerprint()
    work.mkdir(parents=True, exist_ok=True)
    records = {e.episode_id: r for e in episodes if (r := _cached(work, e)) is not None}
    todo = [e for e in episodes if e.episode_id not in records]
    bar = tqdm(total=len(todo), desc="episodes", unit="ep", disable=not progress or not todo, file=sys.stderr)
    if workers or ray_address:
        results = _run_parallel(todo, config, work, max(1, workers), ray_address, lambda: bar.update(1))
    else:
        results = []
        for e in todo:
            results.append(run_one(str(e.path), e.episode_id, e.manifest.sha256, config, str(work)))
            bar.update(1)
    bar.close()
    for r in results:
        records[r["episode_id"]] = r
    datasets = build_datasets(Path(store_root) / DATASETS, work, records, config)
    from trainer.process.report import write_report

    ordered = {e.episode_id: records[e.episode_id] for e in episodes}
    report = write_report(Path(store_root) / REPORT, ordered, datasets, config)
    return ProcessSummary(ordered, datasets, report, len(results), len(episodes) - len(results), list(store.problems))
