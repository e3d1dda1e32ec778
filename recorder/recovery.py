"""Turns leftover `<id>.mcap.partial` files (SIGKILL, power loss) into valid, indexed episodes.

The partial is read record by record until the first damaged or missing byte; everything before
(the header, the episode record, every complete chunk) is rewritten into a new indexed file, which
is verified by reading it back before the partial is removed. What cannot be recovered is moved to
quarantine/ with the reason; nothing is ever deleted on an error path.
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from recorder.episode import meta_dict
from recorder.format import codec
from recorder.format.manifest import STATUS_COMPLETE, STATUS_RECOVERED, make_manifest, manifest_path, sha256_file, write_manifest
from recorder.format.metadata import EPISODE_RECORD, EpisodeMeta, MetadataError
from recorder.format.reader import EpisodeReader, EpisodeReadError
from recorder.format.writer import EpisodeFileWriter
from recorder.store import PARTIAL_SUFFIX, EpisodeStore

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RecoveryResult:
    partial: Path
    recovered: Path | None  # the new .mcap, or None when quarantined
    reason: str  # what happened, in one line
    messages: int = 0


def _records_until_damage(path: Path):
    """Yield records of a possibly truncated MCAP file; stop quietly at the first damage."""
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, validate_crcs=True, record_size_limit=2**30).records:
                yield record
        except Exception as e:  # truncation or corruption: the rest of the file is lost anyway
            log.info("%s: reading stopped at damage (%s)", path.name, type(e).__name__)


def _rewrite(partial: Path, out: Path, compression: str) -> tuple[EpisodeMeta, EpisodeFileWriter, int, int]:
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    writer: EpisodeFileWriter | None = None
    meta: EpisodeMeta | None = None
    last_ns = 0
    count = 0
    for rec in _records_until_damage(partial):
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            channels[rec.id] = rec
        elif isinstance(rec, Metadata) and rec.name == EPISODE_RECORD and writer is None:
            meta = EpisodeMeta.from_mcap(rec.metadata)
            writer = EpisodeFileWriter(out, meta, compression=compression, chunk_seconds=3600, fsync_seconds=3600)
        elif isinstance(rec, Message) and writer is not None:
            ch = channels.get(rec.channel_id)
            sc = schemas.get(ch.schema_id) if ch else None
            if ch is None or sc is None:
                continue
            schema = codec.Schema(sc.name, sc.encoding, ch.message_encoding, sc.data)
            writer.write_encoded(ch.topic, schema, rec.data, rec.log_time, rec.publish_time)
            last_ns = max(last_ns, rec.log_time)
            count += 1
    if writer is None or meta is None:
        raise MetadataError("no episode metadata record before the damage")
    return meta, writer, count, last_ns


def recover_partial(store: EpisodeStore, partial: Path, compression: str = "none") -> RecoveryResult:
    episode_id = partial.name[: -len(PARTIAL_SUFFIX)]
    target = partial.with_name(episode_id + ".mcap")
    tmp = partial.with_name(episode_id + ".mcap.recovering")
    for leftover in (tmp,):  # our own output of an interrupted earlier recovery, never original data
        if leftover.exists():
            leftover.unlink()
    try:
        meta, writer, count, last_ns = _rewrite(partial, tmp, compression)
    except (MetadataError, ValueError) as e:
        if tmp.exists():
            tmp.unlink()
        dest = store.quarantine(partial, f"not recoverable: {e}")
        return RecoveryResult(partial, None, f"moved to {dest}: {e}")
    if count == 0:
        writer.abandon()
        tmp.unlink()
        dest = store.quarantine(partial, "not recoverable: no complete data chunk before the crash")
        return RecoveryResult(partial, None, f"moved to {dest}: no complete data chunk")
    start_ns = meta.start_unix_ns or min(s.first_ns for s in writer.stats.values() if s.count)
    duration_s = max(0.0, (last_ns - start_ns) / 1e9)
    sha, size = writer.finish(duration_s)
    try:  # verify the rewrite before anything else happens to the original
        with EpisodeReader(tmp) as r:
            if sum(r.topic_counts().values()) != count:
                raise EpisodeReadError("message count differs after rewrite")
    except EpisodeReadError as e:
        dest = store.quarantine(partial, f"recovery failed verification: {e}")
        tmp.unlink()
        return RecoveryResult(partial, None, f"moved to {dest}: {e}")
    os.replace(tmp, target)
    topics = {t: s.summary(duration_s) for t, s in writer.stats.items()}
    manifest = make_manifest(
        target, meta_dict(meta), topics, sha, size, STATUS_RECOVERED,
        start_ns, last_ns, stop_reason="recovered after the recorder stopped unexpectedly",
    )
    write_manifest(manifest_path(target), manifest)
    partial.unlink()  # only now: the recovered copy is verified and indexed
    return RecoveryResult(partial, target, f"recovered {count} messages ({duration_s:.1f} s)", count)



def describe_orphan(store: EpisodeStore, episode_file: Path) -> RecoveryResult:
    """A finished `.mcap` whose manifest was never written (crash between rename and manifest)."""
    try:
        with EpisodeReader(episode_file) as r:
            meta, counts, (first, last) = r.meta, r.topic_counts(), r.time_range_ns()
            health = r.health
    except EpisodeReadError as e:
        dest = store.quarantine(episode_file, f"unreadable episode without manifest: {e}")
        return RecoveryResult(episode_file, None, f"moved to {dest}: {e}")
    start_ns = meta.start_unix_ns or first
    duration_s = max(0.0, (last - start_ns) / 1e9)
    topics = {
        t: health.get(t, {"count": n, "mean_rate_hz": round(n / duration_s, 3) if duration_s else 0.0, "max_gap_ms": 0.0, "drops": 0})
        for t, n in counts.items()
    }
    manifest = make_manifest(
        episode_file, meta_dict(meta), topics, sha256_file(episode_file), episode_file.stat().st_size, STATUS_COMPLETE,
        start_ns, last, stop_reason="manifest rewritten after the recorder stopped unexpectedly",
    )
    write_manifest(manifest_path(episode_file), manifest)
    return RecoveryResult(episode_file, episode_file, "manifest rewritten", sum(counts.values()))


def recover_all(store: EpisodeStore, compression: str = "none") -> list[RecoveryResult]:
    """Recover every partial, then describe every episode file that has no manifest."""
    results = [recover_partial(store, p, compression) for p in store.partials()]
    results += [describe_orphan(store, f) for f in store.orphans()]
    return results
