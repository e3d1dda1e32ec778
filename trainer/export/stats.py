"""Feature statistics in the form LeRobot keeps them (meta/stats.json, the episodes' `stats/...`).

Per feature: min, max, mean, std, count and the quantiles q01 q10 q50 q90 q99, each an array of the
feature's shape; images per channel, shape (3, 1, 1), on pixel values scaled to [0, 1].
"""
from __future__ import annotations

from typing import Any

import numpy as np

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{round(q * 100):02d}" for q in QUANTILES)

Stats = dict[str, np.ndarray]


def vector_stats(x: np.ndarray) -> Stats:
    """Statistics over the rows of an (N, D) or (N,) array; every value has shape (D,) or (1,)."""
    x = np.asarray(x, np.float64).reshape(len(x), -1)
    out = {"min": x.min(axis=0), "max": x.max(axis=0), "mean": x.mean(axis=0), "std": x.std(axis=0),
           "count": np.array([len(x)], np.int64)}
    for key, q in zip(QUANTILE_KEYS, np.quantile(x, QUANTILES, axis=0)):
        out[key] = q
    return out


def image_stats(frames: np.ndarray) -> Stats:
    """Per-channel statistics of (n, H, W, 3) uint8 frames, in [0, 1], each of shape (3, 1, 1).

    `count` is the number of frames (LeRobot's convention), not of pixels."""
    px = frames.reshape(-1, 3).astype(np.float64) / 255.0
    out = {"min": px.min(axis=0), "max": px.max(axis=0), "mean": px.mean(axis=0), "std": px.std(axis=0)}
    for key, q in zip(QUANTILE_KEYS, np.quantile(px, QUANTILES, axis=0)):
        out[key] = q
    out = {k: v.reshape(3, 1, 1) for k, v in out.items()}
    out["count"] = np.array([len(frames)], np.int64)
    return out


def aggregate(parts: list[Stats]) -> Stats:
    """Stats of the union of several sets, as LeRobot aggregates episode stats: min and max exact,
    mean and std by the parallel formula, quantiles as the count-weighted mean of the parts'."""
    counts = np.array([int(p["count"][0]) for p in parts], np.float64)
    total = counts.sum()
    w = counts.reshape((-1,) + (1,) * parts[0]["mean"].ndim) / total
    means = np.stack([p["mean"] for p in parts])
    mean = (means * w).sum(axis=0)
    var = ((np.stack([p["std"] for p in parts]) ** 2 + (means - mean) ** 2) * w).sum(axis=0)
    out = {"min": np.min([p["min"] for p in parts], axis=0), "max": np.max([p["max"] for p in parts], axis=0),
           "mean": mean, "std": np.sqrt(var), "count": np.array([int(total)], np.int64)}
    for key in QUANTILE_KEYS:
        out[key] = (np.stack([p[key] for p in parts]) * w).sum(axis=0)
    return out


def to_lists(stats: dict[str, Stats]) -> dict[str, dict[str, Any]]:
    """JSON-ready: every array as (nested) lists of Python numbers."""
    return {feature: {k: v.tolist() for k, v in s.items()} for feature, s in stats.items()}
