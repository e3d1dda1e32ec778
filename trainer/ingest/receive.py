"""One PATCH body into an upload's data file: streamed, never held whole, counted only once durable.

The body is gathered into blocks of `write_block_bytes`; a worker thread writes each block (and
tells the hash worker) while the next one arrives. The request is watched while it streams: a newer
PATCH on the same upload (the client reconnected; this connection is dead but the server has not noticed) or
`body_idle_timeout_s` without a byte (a half-open connection) ends it. How it ended decides what
counts: bytes of a chunk without a checksum that arrived in order are kept (fsynced); a chunk with a
checksum counts only whole and matching; a chunk past the upload's length or a failed write counts
not at all.
"""
from __future__ import annotations

import asyncio
import contextlib
import logging
from concurrent.futures import Executor
from dataclasses import dataclass, field

from starlette.requests import ClientDisconnect, Request

from trainer.ingest.config import ServerConfig
from trainer.ingest.hashing import HashWorker
from trainer.ingest.uploads import DISK_FULL, ChunkWriter, Upload

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Refusal:
    """What the client is told when the chunk did not go in whole (the offset header is added)."""

    status: int
    message: str


class _TooLong(Exception):
    """The PATCH body goes past the upload's length."""


@dataclass
class _Pump:
    """What one PATCH body has brought so far."""

    last: float  # loop time of the last byte (or finished disk write)
    pending: list[bytes] = field(default_factory=list)  # received, not yet written
    pending_bytes: int = 0
    received: int = 0


async def in_thread(pool: Executor, fn, *args):
    """Disk work off the event loop. A cancelled caller still waits for the work to finish, so
    nobody touches a file while a thread is writing it."""
    fut = asyncio.get_running_loop().run_in_executor(pool, fn, *args)
    try:
        return await asyncio.shield(fut)
    except asyncio.CancelledError:
        await asyncio.wait({fut})
        raise


async def receive(request: Request, upload: Upload, checksum: tuple[str, bytes] | None, config: ServerConfig,
                  pool: Executor, hashes: HashWorker) -> Refusal | None:
    """Stream the body into the data file; None when the chunk was committed whole. The caller holds
    the upload's write lock."""
    loop = asyncio.get_running_loop()
    try:
        writer: ChunkWriter = await in_thread(pool, ChunkWriter, upload, checksum, hashes)
    except OSError as e:  # e.g. no room even for the small marker of a checksum chunk
        return Refusal(507 if e.errno in DISK_FULL else 500, f"the server cannot write ({e.strerror or e}); retry later")
    pump = _Pump(last=loop.time())
    task = asyncio.ensure_future(_pump(request, upload, writer, pump, config, pool))
    ended = ""  # why the body ended early: disconnected | idle | stopped | too long | write error
    error: OSError | None = None
    finishing = False  # _finish is handed to a thread: a cancellation meanwhile must not run it again
    try:
        tick = min(1.0, config.body_idle_timeout_s / 4)
        while not task.done():
            await asyncio.wait({task}, timeout=tick)
            if task.done():
                break
            if upload.stop_requested.is_set():
                ended = "stopped"
            elif loop.time() - pump.last > config.body_idle_timeout_s:
                ended = "idle"
            if ended:
                task.cancel()
                await asyncio.wait({task})
        if not ended:
            try:
                task.result()
            except ClientDisconnect:
                ended = "disconnected"
            except _TooLong:
                ended = "too long"
            except OSError as e:
                ended, error = "write error", e
        finishing = True
        return await in_thread(pool, _finish, upload, writer, pump, ended, error, config)
    except BaseException:  # the server shutting down (or a bug): keep what is durable, close the file
        if not finishing:
            if not task.done():
                task.cancel()
            with contextlib.suppress(BaseException):
                await asyncio.wait({task})
            _finish(upload, writer, pump, "shutdown", None, config)
        raise


async def _pump(request: Request, upload: Upload, writer: ChunkWriter, pump: _Pump, config: ServerConfig,
                pool: Executor) -> None:
    """Receive the body into blocks; each block is written by a worker thread while the next one
    arrives, so the network and the disk work overlap. At most two blocks in memory."""
    loop = asyncio.get_running_loop()
    room = upload.info.length - writer.pos
    block, every = config.write_block_bytes, config.fsync_every_bytes
    inflight: asyncio.Future | None = None
    try:
        async for piece in request.stream():
            pump.last = loop.time()
            if not piece:
                continue
            pump.received += len(piece)
            if pump.received > room:
                raise _TooLong
            pump.pending.append(piece)
            pump.pending_bytes += len(piece)
            if pump.pending_bytes >= block:
                data, pump.pending, pump.pending_bytes = pump.pending, [], 0
                if inflight is not None:
                    await _await_write(inflight)
                    if writer.checksum is None and writer.pos - upload.durable_offset >= every:
                        await in_thread(pool, writer.commit)  # a long PATCH: its progress becomes durable
                inflight = loop.run_in_executor(pool, writer.write, data)
                pump.last = loop.time()
        if inflight is not None:
            await _await_write(inflight)
    finally:
        if inflight is not None and not inflight.done():  # never leave a write running behind _finish
            await asyncio.wait({inflight})


async def _await_write(fut: asyncio.Future) -> None:
    """Wait for a block's write; a cancelled waiter still lets the write finish first."""
    try:
        await asyncio.shield(fut)
    except asyncio.CancelledError:
        await asyncio.wait({fut})
        raise


def _finish(upload: Upload, writer: ChunkWriter, pump: _Pump, ended: str, error: OSError | None,
            config: ServerConfig) -> Refusal | None:
    """In a worker thread: commit the chunk or cut it off, and say what the client is told."""
    try:
        if writer.failed is not None and ended != "write error":  # a block's write failed under a cut-off body
            ended, error = "write error", writer.failed
        keep = ended in ("", "disconnected", "idle", "stopped", "shutdown")
        if keep and pump.pending and not (ended and writer.checksum):
            try:
                writer.write(pump.pending)  # bytes that arrived in order: a correct prefix
            except OSError as e:
                keep, ended, error = False, "write error", e
        if not keep:
            writer.rollback(to_chunk_start=ended == "too long")
        elif writer.checksum is not None and (ended or not writer.checksum_matches()):
            writer.rollback()  # unverifiable (cut off) or wrong: the chunk's bytes are discarded
            if not ended:
                return Refusal(460, f"Upload-Checksum ({writer.checksum[0]}) does not match the chunk; "
                                    f"it was discarded, the offset stays {upload.durable_offset}")
        else:
            try:
                writer.commit()
            except OSError as e:
                error, ended = e, "write error"
                writer.rollback()
    except OSError as e:  # even cutting back failed: the next start reads the offset from the file
        error, ended = e, "write error"
        log.error("upload %s: cannot restore a durable offset: %s", upload.info.upload_id, e)
    finally:
        writer.close()
    if ended == "too long":
        return Refusal(400, f"the body goes past Upload-Length {upload.info.length}; nothing of this chunk was written")
    if ended == "write error":
        assert error is not None
        log.warning("upload %s: write failed (%s); offset stays %d", upload.info.upload_id, error, upload.durable_offset)
        return Refusal(507 if error.errno in DISK_FULL else 500,
                       f"the server cannot write ({error.strerror or error}); the offset stays {upload.durable_offset}; retry later")
    if ended == "idle":
        return Refusal(408, f"no bytes for {config.body_idle_timeout_s:g} s; kept {upload.durable_offset}")
    if ended:  # disconnected, stopped by a newer request, or shutdown: nobody reads the answer
        return Refusal(400, f"body ended early ({ended})")
    return None
