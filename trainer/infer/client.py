"""The robot side of the policy socket: `PolicyClient(address).predict(images, ee_pose, timestamp)`.

numpy only (no torch): it runs in the robot controller. Requests and answers are docs/TRAINING.md's
"The socket protocol"; `address` is a Unix socket path or a TCP port on 127.0.0.1.
"""
from __future__ import annotations

import socket
from pathlib import Path
from typing import Any

import numpy as np

from trainer.infer.chunk import ActionChunk
from trainer.infer.wire import IMAGE_PREFIX, Closed, Limits, WireError, receive, send

Address = Path | str | int  # a Unix socket path, or a TCP port on 127.0.0.1


class PolicyServerError(RuntimeError):
    """The server answered with an error (bad request, busy); str() is its one line."""


def connect(address: Address, timeout_s: float) -> socket.socket:
    if isinstance(address, int):
        sock = socket.create_connection(("127.0.0.1", address), timeout=timeout_s)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # small answers go out at once
        return sock
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout_s)
    try:
        sock.connect(str(address))
    except OSError:
        sock.close()
        raise
    return sock


class PolicyClient:
    """One connection to `dexwild serve-policy`; not for several threads at once. OSError when the
    server cannot be reached, PolicyServerError for an error answer, WireError for a garbled one."""

    def __init__(self, address: Address, timeout_s: float = 10.0, limits: Limits = Limits()) -> None:
        self.address, self.timeout_s = address, timeout_s
        self.limits = Limits(limits.header, limits.payload, timeout_s)
        self.sock = connect(address, timeout_s)

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def request(self, header: dict[str, Any], arrays: dict[str, np.ndarray] | None = None,
                ) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """Send one message and wait for its answer; raises PolicyServerError for an error answer."""
        send(self.sock, header, arrays)
        try:
            answer, out = receive(self.sock, self.limits, idle_timeout_s=self.timeout_s)
        except Closed:
            raise WireError("the server closed the connection without an answer", fatal=True) from None
        if not answer.get("ok"):
            raise PolicyServerError(str(answer.get("error", "error answer without a message")))
        return answer, out

    def info(self) -> dict[str, Any]:
        """What the policy takes and gives: cameras, sides, joints, poses_needed, horizon, hz, model_id, ..."""
        answer, _ = self.request({"type": "info"})
        return {k: v for k, v in answer.items() if k not in ("ok", "type", "arrays")}

    def reset(self) -> None:
        """Forget this connection's earlier chunks (temporal ensembling), e.g. at a new episode."""
        self.request({"type": "reset"})

    def predict(self, images: dict[str, np.ndarray], ee_pose: np.ndarray, timestamp: float) -> ActionChunk:
        """The chunk for one observation: images camera -> (H, W, 3) uint8 RGB, ee_pose (n, S*9) oldest first."""
        arrays = {f"{IMAGE_PREFIX}{name}": img for name, img in images.items()}
        arrays["ee_pose"] = np.asarray(ee_pose, np.float64)
        answer, out = self.request({"type": "predict", "timestamp": float(timestamp)}, arrays)
        try:
            return ActionChunk(timestamp=float(answer["timestamp"]), timestamps=out["timestamps"],
                               ee_pose=out["ee_pose"], hand_joints=out["hand_joints"], relative=out["relative"],
                               model_id=str(answer["model_id"]), inference_s=float(answer["inference_ms"]) / 1000,
                               ensembled=out["ensembled"])
        except (KeyError, TypeError, ValueError) as e:
            raise WireError(f"chunk answer lacks {e} (not a dexwild policy server?)") from None
