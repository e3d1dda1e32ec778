"""The policy socket's framing (docs/TRAINING.md "Inference", "The socket protocol"): numpy only.

A message is a 16-byte prefix, a JSON header, then the raw bytes of its arrays:

    magic  b"DXP1"          4 bytes
    header length           uint32 little-endian (at most Limits.header)
    payload length          uint64 little-endian (at most Limits.payload)
    header                  UTF-8 JSON object; its "arrays" lists {"name", "dtype", "shape"}
    payload                 the arrays' bytes, C order, little-endian, in the order listed, back to back

dtypes: uint8, int64, float32, float64. Every size is checked before anything is allocated, and a
header whose arrays do not add up to the payload is refused, so a hostile peer costs at most the
limits. A frame that cannot be read leaves the stream unusable (the server answers once and closes);
a well-framed message with bad contents gets an error answer and the connection goes on.
"""
from __future__ import annotations

import json
import math
import socket
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

MAGIC = b"DXP1"
IMAGE_PREFIX = "image/"  # a request's palm image arrays are named image/<camera>
PREFIX = struct.Struct("<4sIQ")
DTYPES = {"uint8": np.dtype("<u1"), "int64": np.dtype("<i8"), "float32": np.dtype("<f4"), "float64": np.dtype("<f8")}
MAX_ARRAYS = 32
MAX_DIMS = 4


class WireError(ValueError):
    """A message that breaks the framing or its limits; str() is one line. `fatal`: the stream is lost."""

    def __init__(self, message: str, fatal: bool = False) -> None:
        super().__init__(message)
        self.fatal = fatal


class Closed(ConnectionError):
    """The peer closed the connection between two messages."""


@dataclass(frozen=True)
class Limits:
    header: int = 64 * 1024  # bytes of JSON
    payload: int = 64 * 1024 * 1024  # bytes of arrays: 8 cameras of 1920x1080 RGB fit
    frame_timeout_s: float = 10.0  # once a message has begun, all of it must arrive within this


def _parts(header: dict[str, Any], arrays: dict[str, np.ndarray] | None) -> list[Any]:
    """The message as buffers: prefix + header bytes, then each array's memory (not copied when it
    is already contiguous little-endian of an allowed dtype)."""
    bufs, specs = [], []
    for name, a in (arrays or {}).items():
        a = np.asarray(a)
        kind = next((k for k, d in DTYPES.items() if (a.dtype.kind, a.dtype.itemsize) == (d.kind, d.itemsize)), None)
        if kind is None:
            raise WireError(f"array {name!r}: dtype {a.dtype} cannot be sent (allowed: {', '.join(DTYPES)})")
        a = np.array(a, DTYPES[kind], order="C", copy=None)  # 0-d stays 0-d
        bufs.append(memoryview(a.reshape(-1).view(np.uint8)))
        specs.append({"name": name, "dtype": kind, "shape": list(a.shape)})
    head = json.dumps({**header, "arrays": specs}, allow_nan=False).encode()
    return [PREFIX.pack(MAGIC, len(head), sum(b.nbytes for b in bufs)) + head, *bufs]


def encode(header: dict[str, Any], arrays: dict[str, np.ndarray] | None = None) -> bytes:
    """One message: `header` (without "arrays") plus `arrays` (name -> array of an allowed dtype)."""
    return b"".join(_parts(header, arrays))


def send(sock: socket.socket, header: dict[str, Any], arrays: dict[str, np.ndarray] | None = None) -> None:
    """encode() straight onto the socket, the arrays' memory sent without a copy."""
    for part in _parts(header, arrays):
        sock.sendall(part)


def _recv_exact(sock: socket.socket, n: int, first: bool = False) -> bytearray:
    buf = bytearray(n)
    view, got = memoryview(buf), 0
    while got < n:
        try:
            k = sock.recv_into(view[got:], n - got)
        except socket.timeout:
            raise WireError("the message stopped arriving (timed out mid-message)", fatal=True) from None
        if k == 0:
            if first and got == 0:
                raise Closed("peer closed the connection")
            raise WireError(f"the connection closed mid-message ({got} of {n} bytes)", fatal=True)
        got += k
    return buf


def _array_specs(header: dict[str, Any], payload_len: int) -> list[tuple[str, np.dtype, tuple[int, ...]]]:
    specs = header.get("arrays", [])
    if not isinstance(specs, list) or len(specs) > MAX_ARRAYS:
        raise WireError(f"header 'arrays': expected a list of at most {MAX_ARRAYS} entries")
    out, total, names = [], 0, set()
    for i, s in enumerate(specs):
        if not isinstance(s, dict) or not isinstance(s.get("name"), str) or s.get("dtype") not in DTYPES:
            raise WireError(f"header arrays[{i}]: expected {{name, dtype, shape}} with dtype one of {', '.join(DTYPES)}")
        shape = s.get("shape")
        if (not isinstance(shape, list) or len(shape) > MAX_DIMS
                or not all(isinstance(d, int) and not isinstance(d, bool) and 0 <= d < 1 << 31 for d in shape)):
            raise WireError(f"header arrays[{i}] ({s['name'][:40]!r}): shape must be a list of at most {MAX_DIMS} sizes >= 0")
        if s["name"] in names:
            raise WireError(f"header arrays[{i}]: name {s['name'][:40]!r} appears twice")
        names.add(s["name"])
        dtype = DTYPES[s["dtype"]]
        total += math.prod(shape) * dtype.itemsize
        out.append((s["name"], dtype, tuple(shape)))
    if total != payload_len:
        raise WireError(f"header arrays add up to {total} bytes, the payload has {payload_len}")
    return out


def receive(sock: socket.socket, limits: Limits, idle_timeout_s: float | None = None,
            ) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """One message: (header, arrays). Closed between messages; WireError for a bad one (fatal: the
    stream is lost, e.g. a wrong magic or an oversize length; else the next message can be read)."""
    sock.settimeout(idle_timeout_s)
    first = _recv_exact(sock, 1, first=True)  # waits as long as the connection may stay idle
    sock.settimeout(limits.frame_timeout_s)
    magic, head_len, payload_len = PREFIX.unpack(bytes(first + _recv_exact(sock, PREFIX.size - 1)))
    if magic != MAGIC:
        raise WireError(f"not a policy-socket message (magic {magic!r}, expected {MAGIC!r})", fatal=True)
    if head_len > limits.header:
        raise WireError(f"header of {head_len} bytes exceeds the limit of {limits.header}", fatal=True)
    if payload_len > limits.payload:
        raise WireError(f"payload of {payload_len} bytes exceeds the limit of {limits.payload}", fatal=True)
    raw_head = _recv_exact(sock, head_len)
    payload = _recv_exact(sock, payload_len)  # read whole before judging: the stream stays in step
    try:
        header = json.loads(bytes(raw_head).decode())
    except (UnicodeDecodeError, ValueError) as e:
        raise WireError(f"header is not JSON ({type(e).__name__})") from None
    if not isinstance(header, dict):
        raise WireError("header is not a JSON object")
    arrays, offset = {}, 0
    for name, dtype, shape in _array_specs(header, payload_len):
        n = math.prod(shape) * dtype.itemsize
        arrays[name] = np.frombuffer(payload, dtype, count=math.prod(shape), offset=offset).reshape(shape)
        offset += n
    return header, arrays
