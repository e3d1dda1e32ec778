"""The uploader's settings: the `upload:` section of a rig config (docs/UPLOAD.md, "Client")."""
from __future__ import annotations

import ipaddress
import math
import os
import stat
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

from yamlconfig import ConfigValueError

__all__ = ["TokenError", "UploadConfig", "read_token"]

# Inclusive ranges: beyond them a value is a typo (a chunk of 0 or 10 GiB, a timeout of a week).
_BOUNDS: dict[str, tuple[float, float]] = {
    "chunk_mib": (1, 1024),
    "connect_timeout_s": (0.1, 300),
    "read_timeout_s": (0.1, 3600),
    "backoff_base_s": (0.01, 3600),
    "backoff_max_s": (0.01, 86400),
    "retention_days": (0, 3650),
    "min_free_gib": (0, 100_000),
    "scan_interval_s": (0.05, 3600),
    "poll_interval_s": (0.01, 600),
    "max_rejections": (1, 100),
}


@dataclass(kw_only=True)
class UploadConfig:
    # The ingest server's base URL; uploads go to <server_url>/files/, checks to <server_url>/episodes/.
    server_url: str
    # A file holding this device's bearer token (never the token itself: configs get copied and
    # committed). Relative paths are relative to the config file's folder.
    token_file: Path
    chunk_mib: int = 256  # one PATCH (the server fsyncs at its end); with chunk_checksum, what a drop costs
    # An sha256 per PATCH (tus checksum extension): a chunk damaged in transit costs that chunk, not
    # the episode. Off by default: over https TLS already refuses damaged records, and the episode's
    # sha256 is verified end to end either way; it costs a second sha256 on both sides.
    chunk_checksum: bool = False
    connect_timeout_s: float = 10.0
    read_timeout_s: float = 60.0  # per socket operation, so a stalled server or proxy is noticed
    backoff_base_s: float = 2.0  # after a network or server error: wait up to base * 2^n, jittered
    backoff_max_s: float = 300.0
    bandwidth_limit_mbps: float | None = None  # megabits per second; None: as fast as the link goes
    retention_days: float = 7.0  # a verified episode stays on this disk at least this long...
    min_free_gib: float = 50.0  # ...and is removed only while free space is under this
    pause_while_recording: bool = True  # no upload while an episode is being written
    scan_interval_s: float = 30.0  # how often the data root is scanned for new or trashed episodes
    poll_interval_s: float = 2.0  # how often the server is asked whether an episode is verified
    max_rejections: int = 3  # rejected (checksum) this often in a row: failed, a person looks
    # http:// sends the token in clear; allowed to loopback (tests, an SSH tunnel) unless this is set.
    allow_insecure_http: bool = False
    # A CA certificate (PEM) to trust for https:// besides the system's: a lab's own CA. Relative
    # paths are relative to the config file's folder.
    ca_file: Path | None = None

    @property
    def chunk_bytes(self) -> int:
        return self.chunk_mib * 2**20

    @property
    def bandwidth_bytes_per_s(self) -> float | None:
        return None if self.bandwidth_limit_mbps is None else self.bandwidth_limit_mbps * 1e6 / 8

    def validate(self) -> None:
        """Raise yamlconfig.ConfigValueError (field, one-line problem) for the first bad field."""
        for name, (lo, hi) in _BOUNDS.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                    or not lo <= value <= hi:
                raise ConfigValueError(name, f"must be between {lo:g} and {hi:g}, got {value!r}")
        if self.backoff_max_s < self.backoff_base_s:
            raise ConfigValueError("backoff_max_s", f"must be >= backoff_base_s ({self.backoff_base_s:g}), "
                                                    f"got {self.backoff_max_s:g}")
        if self.bandwidth_limit_mbps is not None and not (
                math.isfinite(self.bandwidth_limit_mbps) and 0.01 <= self.bandwidth_limit_mbps <= 100_000):
            raise ConfigValueError("bandwidth_limit_mbps", "must be between 0.01 and 100000 megabits per "
                                                           f"second, or null for no limit; got {self.bandwidth_limit_mbps!r}")
        self._validate_url()
        if str(self.token_file).strip() == "":
            raise ConfigValueError("token_file", "must name a file holding the device token")

    def _validate_url(self) -> None:
        try:
            parts = urlsplit(self.server_url)
            port = parts.port  # raises ValueError on a bad port
        except ValueError as e:
            raise ConfigValueError("server_url", f"not a URL ({e}): {self.server_url!r}") from None
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ConfigValueError("server_url", f"must be http(s)://host[:port][/path], got {self.server_url!r}")
        if parts.query or parts.fragment or parts.username or parts.password:
            raise ConfigValueError("server_url", "must not carry a query, fragment or user:password "
                                                 "(the token goes in token_file)")
        if port == 0:
            raise ConfigValueError("server_url", "port 0 is not a server's port")
        if parts.scheme == "http" and not self.allow_insecure_http and not _is_loopback(parts.hostname):
            raise ConfigValueError("server_url", f"http:// to {parts.hostname} would send the device token "
                                                 "in clear; use https:// (see docs/UPLOAD.md) or set "
                                                 "allow_insecure_http: true on a trusted network")


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class TokenError(RuntimeError):
    """The token file cannot be used; str() says what to do, in one line."""


def read_token(path: Path) -> str:
    """The bearer token in `path` (surrounding whitespace stripped). Refuses a file other users can
    read, as ssh does with keys: a token that leaks lets anyone upload as this device."""
    path = Path(path)
    try:
        st = os.stat(path)
        with open(path, encoding="utf-8") as f:
            token = f.read(4097).strip()
    except FileNotFoundError:
        raise TokenError(f"token file {path} does not exist; put this device's token there (chmod 600)") from None
    except (OSError, UnicodeDecodeError) as e:
        raise TokenError(f"token file {path}: cannot read it ({getattr(e, 'strerror', None) or e})") from None
    if st.st_mode & stat.S_IROTH:
        raise TokenError(f"token file {path} is readable by every user; run: chmod 600 {path}")
    if not token:
        raise TokenError(f"token file {path} is empty; put this device's token there")
    if len(token) > 4096 or any(c.isspace() or not c.isprintable() for c in token):
        raise TokenError(f"token file {path} does not hold one token (one line of printable characters, no spaces)")
    return token


class TokenFile:
    """The device token's file, read again when it changes (its mtime or size) or when asked."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._stamp: tuple[float, int] | None = None

    def read(self) -> str:
        """The token now (TokenError: one line)."""
        token = read_token(self.path)
        try:
            st = os.stat(self.path)
        except OSError as e:  # gone just after it was read
            raise TokenError(f"token file {self.path}: cannot read it ({e.strerror or e})") from None
        self._stamp = (st.st_mtime, st.st_size)
        return token

    def read_if_changed(self) -> str | None:
        """The token when the file changed since the last read (or forget()), else None; TokenError
        when the changed file cannot be used. A file that cannot be looked at counts as unchanged."""
        try:
            st = os.stat(self.path)
        except OSError:
            return None
        return None if self._stamp == (st.st_mtime, st.st_size) else self.read()

    def forget(self) -> None:
        """Read it again at the next read_if_changed()."""
        self._stamp = None
