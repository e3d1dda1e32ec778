"""A small tus 1.0 client (https://tus.io/protocols/resumable-upload) on the standard library.

Why our own and not tuspy (issue 12): tuspy has no request timeouts, holds each chunk in memory with
the whole file as its default chunk, and fingerprints uploads by the first 64 KiB plus the size. Here
every request has a connect and a per-operation read timeout, a PATCH body is streamed from the file
in small pieces (with per-chunk checksums a chunk is read twice, once for its checksum and once to
send, so no chunk is held in memory), and resuming goes by the upload URL the durable queue keeps,
never a fingerprint.
http.client keeps the device side free of another dependency and lets the token bucket sit between
the file and the socket.

One request, one answer: this module never sleeps to retry a network or server error. It raises a
TusError saying in plain words what happened and whether it can pass; the worker (uploader/client.py)
owns the backoff. Within an upload it does follow the protocol: 409 (offset mismatch) -> HEAD and go
on from the server's offset, 460 (checksum mismatch) -> HEAD and send the chunk again.
"""
from __future__ import annotations

import base64
import hashlib
import http.client
import json
import select
import socket
import ssl
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote, urljoin, urlsplit

from uploader.errors import (
    AUTH,
    CHECKSUM,
    CONFLICT,
    DISK_FULL,
    GONE,
    NETWORK,
    REFUSED,
    SERVER,
    Interrupted,
    TusError,
)
from uploader.source import Source, TokenBucket

__all__ = ["Created", "EpisodeWord", "TusClient", "encode_metadata"]

TUS_VERSION = "1.0.0"
MAX_REPLY = 1 << 20  # a reply body bigger than this is not one of ours (episode JSON is < 1 KB)
SENT_REPORT_S = 0.25  # how often on_sent() hears how far a chunk has gone
PAUSE_CHECK_S = 1.0  # how often pause_now() is asked while a chunk goes out (a data-root scan)
MAX_CHECKSUM_RETRIES = 5  # the same chunk refused this often in a row: the file changes under us


@dataclass(frozen=True)
class Created:
    url: str | None  # None when the server says it already stores this episode (no upload needed)
    already_stored: bool = False
    offset: int = 0  # bytes the server holds already (creation-with-upload: those sent with the POST)
    word: EpisodeWord | None = None  # with the POST's body completing the upload: the server's word


@dataclass(frozen=True)
class EpisodeWord:
    """Our server's word on the episode in its answer to an upload's last PATCH (not tus: tusd says
    nothing). `sha256` is the stored MCAP's, given with `stored`; then no GET /episodes/<id> is needed."""

    state: str  # stored | pending | rejected
    sha256: str = ""

    @classmethod
    def from_headers(cls, headers: dict[str, str]) -> EpisodeWord | None:
        state = headers.get("dexwild-episode-state", "").strip().lower()
        return cls(state, headers.get("dexwild-episode-sha256", "").strip().lower()) if state else None


def encode_metadata(meta: dict[str, str]) -> str:
    """tus Upload-Metadata: `key base64(value)` pairs joined by commas."""
    for key in meta:
        if not key or not key.isascii() or any(c in key for c in " ,") or not key.isprintable():
            raise ValueError(f"metadata key {key!r}: ASCII without spaces or commas")
    return ",".join(f"{k} {base64.b64encode(v.encode()).decode('ascii')}" for k, v in meta.items())


def _one_line(text: str, limit: int = 200) -> str:
    line = " ".join(text.split())
    return line if len(line) <= limit else line[:limit - 3] + "..."


def _status_error(status: int, body: bytes, headers: dict[str, str], what: str) -> TusError:
    reason = _one_line(body.decode("utf-8", "replace")) if body else ""
    detail = f": {reason}" if reason else ""
    retry_after = None
    try:
        retry_after = float(headers.get("retry-after", "")) if headers.get("retry-after") else None
    except ValueError:
        pass
    if status == 401 or status == 403:
        return TusError("server refused the token", AUTH, status)
    if status in (404, 410):
        return TusError(f"{what}: the server no longer knows this upload (HTTP {status})", GONE, status)
    if status == 409:
        return TusError(f"{what}: conflict (HTTP 409){detail}", CONFLICT, status)
    if status == 413:
        return TusError(f"{what}: file too large for the server (HTTP 413){detail}", REFUSED, status)
    if status == 460:
        return TusError(f"{what}: chunk damaged in transit (checksum mismatch)", CHECKSUM, status)
    if status == 507:
        return TusError("server disk full", DISK_FULL, status, retry_after)
    if status == 423:  # the server still winds down an earlier PATCH of this upload: soon free
        return TusError(f"{what}: the server is still finishing an earlier request (HTTP 423)", SERVER, status, retry_after)
    if status == 429 or status >= 500:
        return TusError(f"server error (HTTP {status}){detail}", SERVER, status, retry_after)
    return TusError(f"{what}: server refused it (HTTP {status}){detail}", REFUSED, status)


class TusClient:
    """Requests to one tus server. Not thread-safe: one worker thread owns it."""

    def __init__(self, server_url: str, token: str, *, connect_timeout_s: float = 10.0, read_timeout_s: float = 60.0,
                 chunk_bytes: int = 256 * 2**20, limiter: TokenBucket | None = None, ca_file: Path | None = None,
                 chunk_checksum: bool = False) -> None:
        self.base = server_url.rstrip("/") + "/"
        self.files_url = urljoin(self.base, "files/")
        self.token = token
        self.connect_timeout_s = connect_timeout_s
        self.read_timeout_s = read_timeout_s
        self.chunk_bytes = chunk_bytes
        self.limiter = limiter
        self.ca_file = ca_file
        self.chunk_checksum = chunk_checksum  # wanted; used only when the server offers sha256
        self.bytes_sent = 0  # PATCH body bytes handed to the socket, for figures
        self._origin = self._origin_of(self.base)
        self._conn: http.client.HTTPConnection | None = None
        self._checksum: bool | None = None  # learnt from OPTIONS
        self._with_upload: bool | None = None  # ... and whether a POST may carry the first bytes
        # Learnt from OPTIONS: whether the server answers GET /episodes/<id> (ours does; tusd does not).
        self.confirms_episodes: bool | None = None

    # -- connection --------------------------------------------------------------------------------

    @staticmethod
    def _origin_of(url: str) -> tuple[str, str, int]:
        p = urlsplit(url)
        return p.scheme, (p.hostname or "").lower(), p.port or (443 if p.scheme == "https" else 80)

    def owns(self, url: str) -> bool:
        """Whether `url` is on this client's server: the token never goes anywhere else."""
        return self._origin_of(url) == self._origin

    def abort(self) -> None:
        """From another thread: end the request under way now (its send or recv fails at once)."""
        conn = self._conn
        sock = conn.sock if conn is not None else None
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass  # already closed

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def _connection(self) -> http.client.HTTPConnection:
        if self._conn is not None and self._conn.sock is not None:
            # A kept-alive connection that is readable while idle was closed by the server (its idle
            # timeout): reconnect now rather than fail the request and back off for nothing.
            readable, _, _ = select.select([self._conn.sock], [], [], 0)
            if readable:
                self.close()
        if self._conn is None:
            scheme, host, port = self._origin
            if scheme == "https":
                try:
                    context = ssl.create_default_context(cafile=self.ca_file)
                except (OSError, ssl.SSLError) as e:
                    raise TusError(f"ca_file {self.ca_file}: not a usable CA certificate ({e})", REFUSED) from None
                conn: http.client.HTTPConnection = http.client.HTTPSConnection(
                    host, port, timeout=self.connect_timeout_s, context=context)
            else:
                conn = http.client.HTTPConnection(host, port, timeout=self.connect_timeout_s)
            try:
                conn.connect()
            except (OSError, http.client.HTTPException) as e:
                conn.close()
                raise self._network_error(e, connecting=True) from None
            conn.sock.settimeout(self.read_timeout_s)  # from now on: per send/recv operation
            self._conn = conn
        return self._conn

    def _network_error(self, e: BaseException, connecting: bool = False) -> TusError:
        _, host, port = self._origin
        if isinstance(e, TusError):
            return e
        if isinstance(e, socket.gaierror):
            return TusError(f"no network (cannot resolve {host})", NETWORK)
        if isinstance(e, ConnectionRefusedError):
            return TusError(f"server not reachable (connection to {host}:{port} refused)", NETWORK)
        if isinstance(e, TimeoutError):  # socket.timeout is TimeoutError since 3.10
            if connecting:
                return TusError(f"no network (no answer from {host}:{port} in {self.connect_timeout_s:g} s)", NETWORK)
            return TusError(f"server stopped answering (nothing for {self.read_timeout_s:g} s)", NETWORK)
        if isinstance(e, ssl.SSLCertVerificationError):
            return TusError(f"TLS certificate of {host} not trusted ({e.verify_message}); a Wi-Fi login page?", NETWORK)
        if isinstance(e, (ConnectionError, http.client.HTTPException, ssl.SSLError)):
            return TusError(f"connection dropped ({type(e).__name__})", NETWORK)
        if isinstance(e, OSError):
            return TusError(f"no network ({e.strerror or e})", NETWORK)
        raise e  # not a network problem: a bug, let it show

    def _request(self, method: str, url: str, headers: dict[str, str] | None = None, source: Source | None = None,
                 offset: int = 0, n: int = 0, pause_now: Callable[[], bool] | None = None,
                 on_sent: Callable[[int], None] | None = None) -> tuple[int, dict[str, str], bytes]:
        """One request (body: `n` bytes of `source` from `offset`); (status, lower-case headers, body).
        pause_now() is asked while the body goes out; True ends the request there (Interrupted).
        on_sent(position) says a few times a second how far the body has gone (not confirmed yet)."""
        if not self.owns(url):
            raise TusError(f"the server pointed to {url}, which is not {self.base}: not sending the token there", REFUSED)
        p = urlsplit(url)
        target = (p.path or "/") + (f"?{p.query}" if p.query else "")
        all_headers = {"Tus-Resumable": TUS_VERSION, "Authorization": f"Bearer {self.token}",
                       "Content-Length": str(n)}
        all_headers.update(headers or {})
        conn = self._connection()
        try:
            conn.putrequest(method, target, skip_accept_encoding=True)
            for k, v in all_headers.items():
                conn.putheader(k, v)
            conn.endheaders()
            sent_error: BaseException | None = None
            if source is not None and n:
                try:
                    asked = told = time.monotonic()
                    position = offset
                    for piece in source.pieces(offset, n):
                        if pause_now is not None and time.monotonic() - asked >= PAUSE_CHECK_S:
                            asked = time.monotonic()
                            if pause_now():
                                raise Interrupted()
                        if self.limiter is not None:
                            self.limiter.take(len(piece))
                        conn.send(piece)
                        self.bytes_sent += len(piece)
                        position += len(piece)
                        if on_sent is not None and time.monotonic() - told >= SENT_REPORT_S:
                            told = time.monotonic()
                            on_sent(position)
                except (ConnectionError, ssl.SSLError) as e:
                    sent_error = e  # the server may have answered early (401, 413) and closed: read that
            try:
                resp = conn.getresponse()
            except (OSError, http.client.HTTPException):
                if sent_error is not None:
                    raise sent_error from None
                raise
            body = resp.read(MAX_REPLY)  # b"" for HEAD and 204; reading it lets the connection be reused
            reply_headers = {k.lower(): v for k, v in resp.getheaders()}
            if resp.will_close or sent_error is not None or not resp.isclosed():
                self.close()  # not reusable: closed by the server, or a body left unread
            return resp.status, reply_headers, body
        except (TusError, Interrupted):
            self.close()  # mid-body: the server keeps what it received (chunk without checksum)
            raise
        except (OSError, http.client.HTTPException) as e:
            self.close()
            raise self._network_error(e) from None
        except BaseException:
            self.close()  # a bug or Ctrl-C mid-request: the connection is in no state to be reused
            raise

    # -- the protocol ------------------------------------------------------------------------------

    def options(self) -> dict[str, str]:
        """The server's capabilities; also decides whether chunks carry an sha256 checksum."""
        status, headers, body = self._request("OPTIONS", self.files_url)
        if status not in (200, 204):
            raise _status_error(status, body, headers, "OPTIONS")
        versions = [v.strip() for v in headers.get("tus-version", TUS_VERSION).split(",")]
        if TUS_VERSION not in versions:
            raise TusError(f"the server speaks tus {headers.get('tus-version')}, not {TUS_VERSION}", REFUSED)
        extensions = {e.strip() for e in headers.get("tus-extension", "").split(",")}
        algorithms = {a.strip().lower() for a in headers.get("tus-checksum-algorithm", "").split(",")}
        self._checksum = self.chunk_checksum and "checksum" in extensions and "sha256" in algorithms
        self.confirms_episodes = headers.get("dexwild-episodes", "").strip() == "1"
        self._with_upload = "creation-with-upload" in extensions
        return headers

    @property
    def checksums(self) -> bool:
        if self._checksum is None:
            self.options()
        return bool(self._checksum)

    @property
    def with_upload(self) -> bool:
        """Whether the server takes an upload's first bytes with the POST that creates it."""
        if self._with_upload is None:
            self.options()
        return bool(self._with_upload)

    def create(self, length: int, metadata: dict[str, str], source: Source | None = None) -> Created:
        """POST /files/: a new upload of `length` bytes. 200 + `Dexwild-Episode-State: stored`: our server
        already holds this episode with this sha256, nothing to send. `source`: send the bytes with the
        POST (creation-with-upload, one request less) where the server offers it; for small files."""
        headers = {"Upload-Length": str(length), "Upload-Metadata": encode_metadata(metadata)}
        n = length if source is not None and length and self.with_upload else 0
        if n:
            headers |= self._chunk_headers(source, 0, n)
        status, headers, body = self._request("POST", self.files_url, headers, source if n else None, 0, n)
        if status == 200 and headers.get("dexwild-episode-state", "").lower() == "stored":
            return Created(None, already_stored=True)
        if status != 201:
            raise _status_error(status, body, headers, f"creating the upload of {metadata.get('filename', '?')}")
        location = headers.get("location")
        if not location:
            raise TusError("the server created an upload but gave no Location", REFUSED, status)
        url = urljoin(self.files_url, location)
        if not self.owns(url):
            raise TusError(f"the server gave an upload URL on another host ({url}); not following it", REFUSED)
        if not n:
            return Created(url)
        try:
            offset = int(headers["upload-offset"])
        except (KeyError, ValueError):
            raise TusError("the server took the POST's body but gave no valid Upload-Offset", REFUSED, status) from None
        if not 0 <= offset <= length:
            raise TusError(f"the server says offset {offset} for a {length}-byte file", REFUSED, status)
        return Created(url, offset=offset, word=EpisodeWord.from_headers(headers) if offset == length else None)

    def _chunk_headers(self, source: Source, offset: int, n: int) -> dict[str, str]:
        """A body of upload bytes: its Content-Type, and its sha256 where checksums are used (the
        chunk is read once for it, once to send: never held whole)."""
        headers = {"Content-Type": "application/offset+octet-stream"}
        if self.checksums:
            h = hashlib.sha256()
            for piece in source.pieces(offset, n):
                h.update(piece)
            headers["Upload-Checksum"] = "sha256 " + base64.b64encode(h.digest()).decode("ascii")
        return headers

    def head(self, url: str) -> tuple[int, int | None]:
        """(offset the server has durably, Upload-Length or None when deferred)."""
        status, headers, body = self._request("HEAD", url, {"Cache-Control": "no-store"})
        if status not in (200, 204):
            raise _status_error(status, body, headers, "asking for the upload's offset")
        try:
            offset = int(headers["upload-offset"])
            length = int(headers["upload-length"]) if "upload-length" in headers else None
        except (KeyError, ValueError):
            raise TusError("the server's HEAD reply has no valid Upload-Offset", REFUSED, status) from None
        if offset < 0:
            raise TusError(f"the server says offset {offset}", REFUSED, status)
        return offset, length

    def patch(self, url: str, offset: int, source: Source, n: int, pause_now: Callable[[], bool] | None = None,
              on_sent: Callable[[int], None] | None = None) -> tuple[int, dict[str, str]]:
        """Send `n` bytes of `source` at `offset`; the new offset the server reports, and its headers."""
        headers = {"Upload-Offset": str(offset)} | self._chunk_headers(source, offset, n)
        status, reply, body = self._request("PATCH", url, headers, source, offset, n, pause_now, on_sent)
        if status not in (200, 204):
            raise _status_error(status, body, reply, "sending a chunk")
        try:
            new = int(reply["upload-offset"])
        except (KeyError, ValueError):
            raise TusError("the server's PATCH reply has no valid Upload-Offset", REFUSED, status) from None
        if not offset <= new <= offset + n:
            raise TusError(f"the server moved the offset from {offset} to {new} after {n} bytes", REFUSED, status)
        return new, reply

    def upload(self, url: str, source: Source, length: int, on_progress: Callable[[int], None] | None = None,
               keep_going: Callable[[], bool] | None = None, pause_now: Callable[[], bool] | None = None,
               on_sent: Callable[[int], None] | None = None, new: bool = False) -> EpisodeWord | None:
        """Send the rest of `source` to the upload at `url`, from the offset the server has; what the
        last PATCH's answer says of the episode (None: nothing, or nothing was left to send).

        keep_going() is asked between chunks, pause_now() once a second within one; on_progress gets
        the offsets the server confirms, on_sent (for display) how far a chunk has gone meanwhile.
        `new`: the upload was created just now, so it holds nothing yet and needs no HEAD.
        Raises TusError (GONE: create a new upload), Interrupted when either says stop."""
        offset, server_length = (0, length) if new else self.head(url)
        if server_length is not None and server_length != length:
            raise TusError(f"the upload at the server is {server_length} bytes long, the file {length}", GONE)
        if offset > length:
            raise TusError(f"the server holds {offset} bytes of a {length}-byte file", GONE)
        if on_progress:
            on_progress(offset)
        refused, word = 0, None
        while offset < length:
            if keep_going is not None and not keep_going():
                raise Interrupted()
            n = min(self.chunk_bytes, length - offset)
            try:
                offset, reply = self.patch(url, offset, source, n, pause_now, on_sent)
                refused = 0
            except TusError as e:
                if e.status == 409 or e.kind == CHECKSUM:  # out of step or damaged: ask where it is, go on
                    refused += e.kind == CHECKSUM
                    if refused >= MAX_CHECKSUM_RETRIES:
                        raise TusError(f"the same chunk arrived damaged {refused} times in a row", CHECKSUM, e.status) from None
                    offset, _ = self.head(url)
                    continue
                raise
            if on_progress:
                on_progress(offset)
            word = EpisodeWord.from_headers(reply) if offset == length else None
        return word

    def terminate(self, url: str) -> None:
        """DELETE the upload (termination); one the server does not know is gone already."""
        status, headers, body = self._request("DELETE", url)
        if status not in (200, 204, 404, 410):
            raise _status_error(status, body, headers, "ending an upload")

    def episode(self, episode_id: str) -> dict | None:
        """GET /episodes/<id>: the server's word on the episode, or None when it does not know it."""
        status, headers, body = self._request("GET", urljoin(self.base, "episodes/" + quote(episode_id, safe="")),
                                              {"Accept": "application/json"})
        if status == 404:
            return None
        if status != 200:
            raise _status_error(status, body, headers, "asking whether the episode is stored")
        try:
            reply = json.loads(body)
        except ValueError:
            raise TusError("the server's episode reply is not JSON", SERVER, status) from None
        if not isinstance(reply, dict) or not isinstance(reply.get("state"), str):
            raise TusError("the server's episode reply has no state", SERVER, status)
        return reply

    def delete_episode(self, episode_id: str) -> None:
        """DELETE /episodes/<id>: the server moves it out of its raw store. Unknown there: nothing to do."""
        status, headers, body = self._request("DELETE", urljoin(self.base, "episodes/" + quote(episode_id, safe="")))
        if status not in (200, 204, 404):
            raise _status_error(status, body, headers, "deleting the episode on the server")
