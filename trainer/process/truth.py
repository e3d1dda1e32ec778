"""Errors against simulated ground truth, for the processing report only.

Simulated episodes carry the true wrist pose on /sim/<side>/wrist_pose; real episodes have none and
get no such figures. The pipeline itself never calls this module.
"""
from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from devices import topics as T
from recorder.format.reader import EpisodeReader

MATCH_NS = 5_000_000  # a truth sample belongs to the frame captured within 5 ms of it


def has_truth(reader: EpisodeReader) -> bool:
    return any(T.sim_wrist_pose(s) in reader.topic_counts() for s in reader.meta.sides)


def tracking_errors(reader: EpisodeReader, tracks: dict[str, Any]) -> dict[str, dict[str, float]]:
    """Per side: median / p95 rotation (deg) and translation (mm) error of the valid tracked frames."""
    out = {}
    for side, tr in tracks.items():
        gt_t, gt_p, gt_q = [], [], []
        for m in reader.messages([T.sim_wrist_pose(side)]):
            gt_t.append(m.publish_time_ns)
            gt_p.append(m.payload.position)
            gt_q.append(m.payload.orientation)
        if not gt_t or not np.any(tr.valid):
            continue
        gt_t = np.asarray(gt_t)
        idx = np.clip(np.searchsorted(gt_t, tr.t_ns), 0, len(gt_t) - 1)
        near = np.abs(gt_t[idx] - tr.t_ns) <= MATCH_NS
        use = near & tr.valid
        if not use.any():
            continue
        trans = np.linalg.norm(tr.p[use] - np.asarray(gt_p)[idx[use]], axis=1) * 1000
        rot = np.degrees((Rotation.from_quat(tr.quat[use]).inv() * Rotation.from_quat(np.asarray(gt_q)[idx[use]])).magnitude())
        out[side] = {
            "frames": int(use.sum()),
            "rot_deg_median": round(float(np.median(rot)), 4), "rot_deg_p95": round(float(np.percentile(rot, 95)), 4),
            "trans_mm_median": round(float(np.median(trans)), 4), "trans_mm_p95": round(float(np.percentile(trans, 95)), 4),
        }
    return out
