"""What the uploader shows: a snapshot per episode and in total, for the GUI panel and the terminal bar."""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from uploader import local
from uploader.queue import (
    DELETE_QUEUED,
    DELETED_SENT,
    FAILED,
    QUEUED,
    REMOVED,
    TRASHED,
    UPLOADING,
    VERIFIED,
    VERIFYING,
    QueueEntry,
)

__all__ = ["NOT_CONFIRMED", "EpisodeView", "UploadState", "snapshot"]

# An episode sent whole to a tus server that has no GET /episodes (tusd): it cannot be confirmed, so
# it stays `verifying` with this as its last error, and its local copy is kept.
NOT_CONFIRMED = "sent; this server cannot confirm episodes (not a dexwild ingest server), so the copy stays here"


@dataclass(frozen=True)
class EpisodeView:
    episode_id: str
    state: str  # see uploader.queue.STATES
    bytes_total: int  # manifest + MCAP
    bytes_done: int  # confirmed by the server; for the episode being sent, how far it has gone
    rate_bps: float  # bytes per second while uploading, else 0
    attempts: int
    last_error: str  # plain words, "" when none
    retry_in_s: float  # when it is waiting for a backoff, else 0


@dataclass(frozen=True)
class UploadState:
    """A snapshot for the GUI panel and the terminal bar."""

    running: bool
    paused: str  # "" or why: "recording", "paused"
    blocked: str  # "" or what stops every upload ("server refused the token")
    queued: int
    uploading: int  # sending, or sent and waiting for the server's verification
    unconfirmed: int  # of those, sent whole to a server that cannot confirm episodes (NOT_CONFIRMED)
    done: int  # verified (local copy kept or removed)
    failed: int
    bytes_total: int  # of episodes to send or sent, trashed ones not counted
    bytes_done: int
    rate_bps: float
    current: str  # the episode being sent, "" when none
    last_error: str
    retry_in_s: float  # seconds until requests resume after an error, 0 when not waiting
    episodes: tuple[EpisodeView, ...]
    problems: tuple[str, ...]  # data-root files the last scan could not use



def snapshot(root: Path, rows: list[QueueEntry], *, running: bool, paused: str, blocked: str, current: str,
             current_done: int, rate_bps: float, last_error: str, retry_in_s: float,
             problems: tuple[str, ...]) -> UploadState:
    """The state of the queue's rows plus what the worker holds in memory (the episode under way)."""
    now, views = time.time(), []
    for r in rows:
        if r.state in (TRASHED, DELETED_SENT):
            continue
        total = r.bytes + local.manifest_size(root, r)
        done = total if r.state in (VERIFIED, REMOVED) else (current_done if r.episode_id == current else r.bytes_confirmed)
        views.append(EpisodeView(r.episode_id, r.state, total, min(done, total),
                                 rate_bps if r.episode_id == current else 0.0, r.attempts, r.last_error,
                                 max(0.0, r.next_attempt_unix - now) if r.next_attempt_unix else 0.0))
    counts = {s: sum(1 for v in views if v.state == s) for s in (QUEUED, UPLOADING, VERIFYING, FAILED)}
    sent = [v for v in views if v.state != DELETE_QUEUED]
    return UploadState(
        running=running, paused=paused, blocked=blocked, queued=counts[QUEUED],
        uploading=counts[UPLOADING] + counts[VERIFYING],
        unconfirmed=sum(1 for v in views if v.state == VERIFYING and v.last_error == NOT_CONFIRMED), done=sum(1 for v in views if v.state in (VERIFIED, REMOVED)),
        failed=counts[FAILED], bytes_total=sum(v.bytes_total for v in sent), bytes_done=sum(v.bytes_done for v in sent),
        rate_bps=rate_bps, current=current, last_error=last_error, retry_in_s=retry_in_s,
        episodes=tuple(views), problems=problems)
