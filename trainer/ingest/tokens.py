"""Per-device bearer tokens: the config holds only their sha256; comparison is constant-time."""
from __future__ import annotations

import hashlib
import hmac
import secrets

from trainer.ingest.config import TokenEntry

PREFIX = "dw_"  # recognisable in a config file or a log, so a leaked token is easy to spot


def token_hash(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def new_token() -> str:
    """A fresh random token (256 bits)."""
    return PREFIX + secrets.token_urlsafe(32)


def new_token_text(name: str, viewer: bool = False) -> str:
    """What `dexwild serve --new-token DEVICE` (or `--new-viewer-token NAME`) prints: the token once,
    and the config line with its hash."""
    token = new_token()
    use, section, key = (("it is the dashboard password", "viewers", "name") if viewer
                         else ("put it in the device's uploader config", "tokens", "device"))
    return (f"{'viewer ' if viewer else ''}token for {name} (shown once; {use}): {token}\n"
            f"add to the server config under {section}:\n"
            f'  - {{{key}: {name}, sha256: "{token_hash(token)}"}}\n')  # quoted: an all-digit hash is still a string


class TokenCheck:
    """Which device a bearer token belongs to, or None. Every configured hash is compared (no early
    exit), each with hmac.compare_digest, so timing says nothing about which or how much matched."""

    def __init__(self, entries: list[TokenEntry]) -> None:
        self._entries = [(e.device, e.sha256.encode("ascii")) for e in entries]

    def device_for(self, authorization: str | None) -> str | None:
        if not authorization:
            return None
        scheme, _, token = authorization.partition(" ")
        if scheme.lower() != "bearer" or not token.strip():
            return None
        presented = token_hash(token.strip()).encode("ascii")
        found = None
        for device, digest in self._entries:
            if hmac.compare_digest(presented, digest):
                found = device
        return found
