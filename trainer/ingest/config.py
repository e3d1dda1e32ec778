"""The ingest server's config (`configs/server.yaml`), loaded strictly by yamlconfig."""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from contract.names import NAME_PATTERN
from yamlconfig import ConfigValueError, load_yaml_dataclass

_HEX64 = re.compile(r"[0-9a-f]{64}")
GiB = 2**30
MiB = 2**20


@dataclass
class TokenEntry:
    """One device allowed to upload: its name and the sha256 (hex) of its token, never the token."""

    device: str
    sha256: str

    def validate(self) -> None:
        if not NAME_PATTERN.fullmatch(self.device) or len(self.device) > 64:
            raise ConfigValueError("device", f"{self.device!r} is not a device name (letters, digits, '_', '.', '-')")
        if not _HEX64.fullmatch(self.sha256):
            raise ConfigValueError("sha256", "expected the token's sha256 as 64 lowercase hex digits "
                                             "(make one with `dexwild serve --new-token DEVICE`)")


@dataclass
class ViewerEntry:
    """One person allowed to see the dashboard (GET /, /report/): a name and the sha256 (hex) of a
    viewer token. Separate from device tokens: a mini-PC left in a hotel must not open the lab's data."""

    name: str
    sha256: str

    def validate(self) -> None:
        if not NAME_PATTERN.fullmatch(self.name) or len(self.name) > 64:
            raise ConfigValueError("name", f"{self.name!r} is not a viewer name (letters, digits, '_', '.', '-')")
        if not _HEX64.fullmatch(self.sha256):
            raise ConfigValueError("sha256", "expected the token's sha256 as 64 lowercase hex digits "
                                             "(make one with `dexwild serve --new-token NAME`)")


@dataclass
class ServerConfig:
    store: Path = Path("server-store")  # relative: to the config file's folder
    host: str = "127.0.0.1"  # local by default; TLS and the outside world go through a reverse proxy
    port: int = 8750
    tokens: list[TokenEntry] = field(default_factory=list)
    viewers: list[ViewerEntry] = field(default_factory=list)  # the dashboard (HTTP Basic); none: it is off
    max_upload_bytes: int = 64 * GiB
    min_free_bytes: int = 1 * GiB  # creation answers 507 when an upload would leave less free
    expiry_days: float = 7.0  # incomplete uploads are removed this long after their last write
    max_chunk_bytes: int = 0  # a PATCH body over this is refused (0: only the upload's length limits it)
    fsync_every_bytes: int = 64 * MiB  # a long PATCH without checksum becomes durable this often
    write_block_bytes: int = 1 * MiB  # body pieces are gathered to this size per write
    body_idle_timeout_s: float = 60.0  # a PATCH that sends nothing this long is ended
    lock_wait_s: float = 10.0  # a PATCH waits this long for a previous one on the same upload to stop
    sweep_interval_s: float = 3600.0  # how often expired uploads are removed

    def validate(self) -> None:
        if not 0 < self.port < 65536:
            raise ConfigValueError("port", f"expected 1..65535, got {self.port}")
        positive = {"max_upload_bytes": self.max_upload_bytes, "expiry_days": self.expiry_days,
                    "fsync_every_bytes": self.fsync_every_bytes, "write_block_bytes": self.write_block_bytes,
                    "body_idle_timeout_s": self.body_idle_timeout_s, "lock_wait_s": self.lock_wait_s,
                    "sweep_interval_s": self.sweep_interval_s}
        for name, value in positive.items():
            if value <= 0:
                raise ConfigValueError(name, f"must be above 0, got {value}")
        for name in ("min_free_bytes", "max_chunk_bytes"):
            if getattr(self, name) < 0:
                raise ConfigValueError(name, f"must be 0 or more, got {getattr(self, name)}")
        if self.write_block_bytes > 64 * MiB:
            raise ConfigValueError("write_block_bytes", "at most 64 MiB (it is held in memory per upload)")
        seen: dict[str, int] = {}
        for i, t in enumerate(self.tokens):
            if t.device in seen:
                raise ConfigValueError(f"tokens[{i}].device", f"{t.device!r} is listed twice (first: tokens[{seen[t.device]}])")
            seen[t.device] = i
        names: dict[str, int] = {}
        for i, v in enumerate(self.viewers):
            if v.name in names:
                raise ConfigValueError(f"viewers[{i}].name", f"{v.name!r} is listed twice (first: viewers[{names[v.name]}])")
            names[v.name] = i


def load_server_config(path: str | os.PathLike[str]) -> ServerConfig:
    """Load and check the server config; yamlconfig.ConfigError (one line) when it is wrong.
    A relative `store` is relative to the config file's folder, as a rig config's data_root is."""
    config = load_yaml_dataclass(ServerConfig, path)
    config.store = Path(os.path.normpath(Path(path).absolute().parent / config.store.expanduser()))
    return config
