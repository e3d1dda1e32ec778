"""The HTTP side of the ingest server: tus 1.0 routes under /files/, episode routes under /episodes.

Request bodies are streamed to disk in blocks of `write_block_bytes` by a worker thread (never held
whole); a PATCH answers only after fsync, so `Upload-Offset` is always bytes durably on disk. One
PATCH writes an upload at a time: a newer one asks a hanging older one to stop (a connection that
died without the server noticing) and waits for it, as tusd does. The wire protocol is in
docs/UPLOAD.md. `GET /` is the data manager's dashboard and `GET /report/...` the processing report,
both for viewers only (trainer/ingest/dashboard.py).
"""
from __future__ import annotations

import asyncio
import base64
import binascii
import contextlib
import logging
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from email.utils import formatdate
from typing import Any, AsyncIterator, Callable

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response

from contract.manifest import MAX_MANIFEST_BYTES
from contract.names import UnsafeName, check_name
from trainer.ingest.config import ServerConfig
from trainer.ingest.dashboard import Dashboard, ViewerCheck
from trainer.ingest.episodes import EpisodeBook, Outcome
from trainer.ingest.jobs import IngestDB
from trainer.ingest.tokens import TokenCheck
from trainer.ingest.receive import in_thread, receive
from trainer.ingest.uploads import UPLOAD_ID, BadUpload, Upload, UploadInfo, UploadTable

log = logging.getLogger(__name__)

TUS_VERSION = "1.0.0"
TUS_EXTENSIONS = "creation,creation-with-upload,termination,expiration,checksum"
CHECKSUMS = ("sha256", "sha1", "md5")  # tuspy's default is sha1; sha256 is what our client sends
STATE_HEADER = "Dexwild-Episode-State"
SHA256_HEADER = "Dexwild-Episode-Sha256"  # with `stored`: the client needs no GET /episodes/<id> to verify
OCTET_STREAM = "application/offset+octet-stream"


def _text(status: int, message: str = "", headers: dict[str, str] | None = None) -> Response:
    """A tus answer: every one carries Tus-Resumable; errors are one line of plain text."""
    h = {"Tus-Resumable": TUS_VERSION, **(headers or {})}
    return Response(message + "\n" if message else None, status_code=status, headers=h, media_type="text/plain")


def _http_date(unix: float) -> str:
    return formatdate(unix, usegmt=True)  # RFC 7231 IMF-fixdate, as Upload-Expires asks


def _parse_checksum(header: str | None) -> tuple[str, bytes] | None:
    if not header:
        return None
    alg, _, digest = header.strip().partition(" ")
    if alg not in CHECKSUMS:
        raise BadUpload(f"Upload-Checksum algorithm {alg[:20]!r} is not supported (use one of {', '.join(CHECKSUMS)})")
    try:
        return alg, base64.b64decode(digest.strip(), validate=True)
    except binascii.Error:
        raise BadUpload("Upload-Checksum: the digest is not base64") from None


def _body_size(request: Request, chunked_ok: bool = False) -> int | None:
    """The body's length from Content-Length; 0 for none. A body without one (chunked) is None where
    `chunked_ok` (a PATCH: its bytes are counted as they come), else refused (a POST: whether it has
    a body at all must be known before the upload is created)."""
    if "content-length" not in request.headers:
        if "chunked" in request.headers.get("transfer-encoding", "").lower():
            if chunked_ok:
                return None
            raise BadUpload("a POST with a body needs a Content-Length")
        return 0
    value = request.headers["content-length"].strip()
    if not value.isdigit():
        raise BadUpload("Content-Length is not a number")
    return int(value)


def _not_upload_bytes(request: Request) -> Response | None:
    """415 unless the body is declared as upload bytes (a PATCH's, or a POST's with its creation)."""
    if request.headers.get("content-type", "").split(";")[0].strip().lower() != OCTET_STREAM:
        return _text(415, f"Content-Type must be {OCTET_STREAM}")
    return None


def _int_header(request: Request, name: str) -> int:
    value = request.headers.get(name)
    if value is None or not value.strip().isdigit():
        raise BadUpload(f"{name} must be a non-negative integer, got {value!r}")
    return int(value)


class IngestServer:
    """The state behind the routes: config, tokens, upload table, episodes, database."""

    def __init__(self, config: ServerConfig) -> None:
        self.config = config
        self.tokens = TokenCheck(config.tokens)
        config.store.mkdir(parents=True, exist_ok=True)
        self.db = IngestDB(config.store)
        self.uploads = UploadTable(config.store)
        self.book = EpisodeBook(config.store, self.uploads, self.db)
        self._pool = ThreadPoolExecutor(max_workers=16, thread_name_prefix="ingest-io")
        self.dashboard = Dashboard(config.store, self.db, self.uploads, ViewerCheck(config.viewers), self._in_thread)
        self._settle_lock: asyncio.Lock | None = None  # one completion or deletion at a time

    # -- life ------------------------------------------------------------------------------------

    def start(self) -> None:
        """At start, before serving: what a crash left is settled, expired uploads go."""
        for problem in self.uploads.problems:
            log.warning("upload table: %s", problem)
        added = self.book.sync_from_store()
        if added:
            log.info("%d episode(s) found in the raw store that the database lacked; recorded as stored", added)
        for episode_id, outcome in self.book.recover():
            log.info("recovered %s: %s %s", episode_id, outcome.state, outcome.reason)
        self.sweep()

    def sweep(self) -> int:
        """Remove expired uploads that no request is writing; returns how many."""
        expired = [u for u in self.uploads.expired(self.config.expiry_days)
                   if u.write_lock is None or not u.write_lock.locked()]
        for u in expired:
            log.info("upload %s (%s of %s) expired; removed", u.info.upload_id, u.info.role, u.info.episode_id)
            self.uploads.remove(u)
        return len(expired)

    def close(self) -> None:
        self._pool.shutdown(wait=True)
        self.uploads.close()
        self.db.close()

    async def _in_thread(self, fn: Callable[..., Any], *args: Any) -> Any:
        return await in_thread(self._pool, fn, *args)

    def _settling(self) -> asyncio.Lock:
        if self._settle_lock is None:
            self._settle_lock = asyncio.Lock()
        return self._settle_lock

    # -- checks ----------------------------------------------------------------------------------

    def _device(self, request: Request, tus: bool = True) -> str | Response:
        if tus and request.headers.get("tus-resumable") != TUS_VERSION:
            return _text(412, f"Tus-Resumable: {TUS_VERSION} is required", {"Tus-Version": TUS_VERSION})
        device = self.tokens.device_for(request.headers.get("authorization"))
        if device is None:
            return _text(401, "missing or unknown device token (Authorization: Bearer <token>)",
                         {"WWW-Authenticate": 'Bearer realm="dexwild"'})
        return device

    def _owned_upload(self, request: Request, upload_id: str) -> Upload | Response:
        """The upload a /files/<id> request names, if the requesting device made it; or the refusal."""
        device = self._device(request)
        return device if isinstance(device, Response) else self._upload(upload_id, device)

    def _upload(self, upload_id: str, device: str) -> Upload | Response:
        upload = self.uploads.get(upload_id) if UPLOAD_ID.fullmatch(upload_id) else None
        if upload is None or upload.info.device != device:  # another device's upload is none of its business
            return _text(404, "no such upload (create a new one)")
        if not upload.complete and upload.expires_unix(self.config.expiry_days) < time.time() and not (
                upload.write_lock is not None and upload.write_lock.locked()):
            self.uploads.remove(upload)
            return _text(410, "this upload expired and was removed (create a new one)")
        return upload

    def _expires(self, upload: Upload) -> str:
        return _http_date(upload.expires_unix(self.config.expiry_days))

    # -- tus routes ------------------------------------------------------------------------------

    async def options(self, request: Request) -> Response:
        return _text(204, headers={"Tus-Version": TUS_VERSION, "Tus-Extension": TUS_EXTENSIONS,
                                   "Tus-Checksum-Algorithm": ",".join(CHECKSUMS),
                                   "Tus-Max-Size": str(self.config.max_upload_bytes),
                                   # ours, not tus: GET /episodes/<id> says when an episode is verified
                                   "Dexwild-Episodes": "1"})

    async def create(self, request: Request) -> Response:
        device = self._device(request)
        if isinstance(device, Response):
            return device
        try:
            if "upload-defer-length" in request.headers:
                raise BadUpload("Upload-Defer-Length is not supported: give Upload-Length")
            length = _int_header(request, "upload-length")
            body = _body_size(request)  # creation-with-upload: the first bytes come with the POST
            refused = (_not_upload_bytes(request) or self._chunk_refusal(body, 0, length)) if body else None
            if refused is not None:
                return refused
            checksum = _parse_checksum(request.headers.get("upload-checksum")) if body else None
            info = UploadInfo.from_request(UploadTable.new_id(), length, request.headers.get("upload-metadata", ""), device)
        except BadUpload as e:
            return _text(400, str(e))
        limit = MAX_MANIFEST_BYTES if info.role == "manifest" else self.config.max_upload_bytes
        if length > limit:
            return _text(413, f"Upload-Length {length} is over this server's limit of {limit} bytes for a {info.role}")
        known = self.book.on_create(info)
        if known is not None:
            if known.conflict:
                return _text(409, known.reason, {STATE_HEADER: "stored"})
            return _text(200, f"episode {info.episode_id} is already stored", {STATE_HEADER: "stored"})
        short = self._space_short(length)
        if short:
            return _text(507, short)
        upload = await self._in_thread(self.uploads.create, info)
        log.info("upload %s created by %s: %s of %s, %d bytes", info.upload_id, device, info.role, info.episode_id, length)
        created = {"Location": f"/files/{info.upload_id}", "Upload-Expires": self._expires(upload)}
        if not body:
            return _text(201, headers=created)
        # The body as a first PATCH at offset 0. However it ends, the upload exists: the answer says
        # where it is and how much of it is durable, so that the client can go on with PATCH.
        answer = await self._take_chunk(request, upload, 0, checksum)
        if isinstance(answer, Response):
            answer.headers.update(created | {"Upload-Offset": str(upload.durable_offset)})
            return answer
        return _text(201, headers=created | answer)

    def _space_short(self, length: int) -> str:
        """Why the disk cannot take `length` more bytes (counting what open uploads still need), or ''."""
        free = shutil.disk_usage(self.config.store).free
        promised = sum(u.info.length - u.durable_offset for u in self.uploads.all())
        if free - promised - length < self.config.min_free_bytes:
            return (f"the server's disk is too full for {length} more bytes ({free} free, {promised} promised to "
                    f"uploads in progress, {self.config.min_free_bytes} kept free); retry later")
        return ""

    async def head(self, request: Request, upload_id: str) -> Response:
        upload = self._owned_upload(request, upload_id)
        if isinstance(upload, Response):
            return upload
        return _text(200, headers={"Upload-Offset": str(upload.durable_offset), "Upload-Length": str(upload.info.length),
                                   "Cache-Control": "no-store", "Upload-Expires": self._expires(upload),
                                   "Upload-Metadata": upload.info.metadata_header})

    async def terminate(self, request: Request, upload_id: str) -> Response:
        upload = self._owned_upload(request, upload_id)
        if isinstance(upload, Response):
            return upload
        async with self._writing(upload) as got:
            if not got:
                return _text(423, "the upload is being written; retry")
            await self._in_thread(self.uploads.remove, upload)
        return _text(204)

    @contextlib.asynccontextmanager
    async def _writing(self, upload: Upload) -> AsyncIterator[bool]:
        """Hold the upload's write lock, asking a PATCH that holds it to stop; yields False on timeout."""
        if upload.write_lock is None:
            upload.write_lock, upload.stop_requested = asyncio.Lock(), asyncio.Event()
        if upload.write_lock.locked():
            upload.stop_requested.set()
        # Not asyncio.wait_for: on 3.11 it can time out after the lock was taken, leaking it for good.
        acquire = asyncio.ensure_future(upload.write_lock.acquire())
        await asyncio.wait({acquire}, timeout=self.config.lock_wait_s)
        if not acquire.done():
            acquire.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                if await acquire:  # it got the lock after all, just as it was cancelled
                    upload.write_lock.release()
            yield False
            return
        try:
            upload.stop_requested.clear()
            yield True
        finally:
            upload.write_lock.release()

    async def patch(self, request: Request, upload_id: str) -> Response:
        upload = self._owned_upload(request, upload_id)
        if isinstance(upload, Response):
            return upload
        refused = _not_upload_bytes(request)
        if refused is not None:
            return refused
        try:
            offset = _int_header(request, "upload-offset")
            checksum = _parse_checksum(request.headers.get("upload-checksum"))
            size = _body_size(request, chunked_ok=True)
        except BadUpload as e:
            return _text(400, str(e))
        refused = self._chunk_refusal(size, offset, upload.info.length)
        if refused is not None:
            return refused
        answer = await self._take_chunk(request, upload, offset, checksum)
        return answer if isinstance(answer, Response) else _text(204, headers=answer)

    def _chunk_refusal(self, size: int | None, offset: int, length: int) -> Response | None:
        """Why a body of `size` bytes (None: not said) cannot go into an upload of `length` at `offset`,
        before any byte is written; None when it may."""
        if size is not None and offset + size > length:
            return _text(400, f"this chunk ({size} bytes at {offset}) would pass Upload-Length {length}; nothing written")
        if size is not None and self.config.max_chunk_bytes and size > self.config.max_chunk_bytes:
            return _text(413, f"a chunk may be at most {self.config.max_chunk_bytes} bytes on this server")
        return None

    async def _take_chunk(self, request: Request, upload: Upload, offset: int,
                          checksum: tuple[str, bytes] | None) -> Response | dict[str, str]:
        """The request's body into the upload at `offset`, and the episode settled when that completes
        it; the answer's headers, or the refusal."""
        async with self._writing(upload) as got:
            if not got:
                return _text(423, "another request is still writing this upload; retry shortly")
            if upload.removed:
                return _text(404, "no such upload (create a new one)")
            if offset != upload.durable_offset:
                return _text(409, f"Upload-Offset {offset} is not the server's {upload.durable_offset} (HEAD, then resume)",
                             {"Upload-Offset": str(upload.durable_offset)})
            refused = await receive(request, upload, checksum, self.config, self._pool, self.uploads.hashes)
            if refused is not None:
                return _text(refused.status, refused.message, {"Upload-Offset": str(upload.durable_offset)})
        headers = {"Upload-Offset": str(upload.durable_offset), "Upload-Expires": self._expires(upload)}
        if not upload.complete:
            return headers
        async with self._settling():
            outcome: Outcome = await self._in_thread(self.book.settle, upload.info.episode_id)
        headers[STATE_HEADER] = outcome.state
        if outcome.state == "stored" and not outcome.conflict:
            headers[SHA256_HEADER] = outcome.sha256
        if outcome.conflict:
            return _text(409, outcome.reason, headers)
        if outcome.disk_full:
            return _text(507, outcome.reason, headers)
        return headers

    # -- episode routes --------------------------------------------------------------------------

    async def list_episodes(self, request: Request) -> Response:
        device = self._device(request, tus=False)
        if isinstance(device, Response):
            return device
        # Every stored episode, rendered off the loop: at 10,000 episodes it took 0.5 s there.
        return await self._in_thread(lambda: JSONResponse(self.book.stored()))

    def _episode_device(self, request: Request, episode_id: str) -> str | Response:
        """The device asking about an episode by id (an /episodes/<id> route), or the refusal."""
        device = self._device(request, tus=False)
        if isinstance(device, Response):
            return device
        try:
            check_name(episode_id, "episode_id")
        except UnsafeName as e:
            return _text(400, str(e))
        return device

    async def episode(self, request: Request, episode_id: str) -> Response:
        device = self._episode_device(request, episode_id)
        if isinstance(device, Response):
            return device
        status = self.book.status(episode_id)
        if status is None:
            why = "was deleted" if self.book.deleted(episode_id) else "is not known here"
            return _text(404, f"episode {episode_id} {why}")
        return JSONResponse(status)

    async def delete_episode(self, request: Request, episode_id: str) -> Response:
        device = self._episode_device(request, episode_id)
        if isinstance(device, Response):
            return device
        async with self._settling():
            found = await self._in_thread(self.book.delete, episode_id, device)
        if found is None:
            return _text(409, f"episode {episode_id} was stored by another device; only that one may delete it")
        return _text(204) if found else _text(404, f"episode {episode_id} is not stored here")


def build_app(config: ServerConfig) -> FastAPI:
    """The ASGI app for `config`; its state is opened and recovered when the app starts."""
    server = IngestServer(config)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        await asyncio.get_running_loop().run_in_executor(None, server.start)

        async def sweeper() -> None:
            while True:
                await asyncio.sleep(config.sweep_interval_s)
                server.sweep()  # on the loop, like every PATCH's lock: none can start on an upload being removed

        task = asyncio.create_task(sweeper())
        try:
            yield
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            server.close()

    app = FastAPI(title="dexwild ingest", lifespan=lifespan, docs_url=None, redoc_url=None, openapi_url=None)
    app.state.ingest = server
    for path in ("/files", "/files/"):
        app.add_api_route(path, server.options, methods=["OPTIONS"])
        app.add_api_route(path, server.create, methods=["POST"])
    app.add_api_route("/files/{upload_id}", server.head, methods=["HEAD"])
    app.add_api_route("/files/{upload_id}", server.patch, methods=["PATCH"])
    app.add_api_route("/files/{upload_id}", server.terminate, methods=["DELETE"])
    app.add_api_route("/episodes", server.list_episodes, methods=["GET"])
    app.add_api_route("/episodes/{episode_id}", server.episode, methods=["GET"])
    app.add_api_route("/episodes/{episode_id}", server.delete_episode, methods=["DELETE"])
    app.add_api_route("/", server.dashboard.home, methods=["GET"])
    for path in ("/report", "/report/"):
        app.add_api_route(path, server.dashboard.report_index, methods=["GET"])
    app.add_api_route("/report/{name:path}", server.dashboard.report, methods=["GET"])
    return app
