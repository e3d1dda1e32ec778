"""One episode from raw MCAP to aligned arrays at the policy rate, or a rejection with reasons.

Steps: read the streams (through contract) -> wrist tracking (human) or robot EE stream ->
filters -> fill tracking gaps -> retarget the glove (human) or take the robot's joints -> align at
the policy rate -> palm images at 224 x 224. Dataset-wide steps (percentile clipping, smoothing,
state/action layout) come later, in trainer.process.dataset. Simulated truth is never read here.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from contract import quality
from contract import topics as T
from contract.samples import JointPositions, JpegImage, Pose, Skeleton
from contract.hands import joint_names
from contract.reader import EpisodeReader, EpisodeReadError
from trainer.process.align import interp_linear, interp_poses, nearest_within, policy_times, regular_stamps
from trainer.process.config import ProcessConfig
from trainer.process.images import pack, policy_image
from trainer.process.retarget import retarget_episode
from trainer.process.tracking import EpisodeTracker, WristTrack
from trainer.process.trajectory import fill_gaps, find_outliers

KEPT, REJECTED = "kept", "rejected"


@dataclass
class EpisodeOutcome:
    episode_id: str
    status: str  # kept | rejected
    reasons: list[str] = field(default_factory=list)
    stats: dict[str, Any] = field(default_factory=dict)  # what the report shows
    arrays: dict[str, np.ndarray] = field(default_factory=dict)  # t, valid, p, quat, joints (steps x sides x ...)
    # arrays["tracked"] (steps, sides) bool: the wrist pose of the step lies between two tracked
    # frames (False: it was filled across a tracking gap); all True for a robot's own EE stream.
    images: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # camera -> packed JPEGs
    tracks: dict[str, Any] = field(default_factory=dict)  # side -> WristTrack (for error reports; not stored)


@dataclass
class _Streams:
    cameras: dict[str, tuple[list[int], list[bytes], int]] = field(default_factory=dict)  # name -> t, jpeg, rotation
    glove: dict[str, tuple[list[int], list[np.ndarray]]] = field(default_factory=dict)
    ee: dict[str, tuple[list[int], list[np.ndarray], list[np.ndarray]]] = field(default_factory=dict)
    joints: dict[str, tuple[list[int], list[np.ndarray], tuple[str, ...]]] = field(default_factory=dict)
    tracking_t: list[int] = field(default_factory=list)  # every tracking frame's stamp (tracked or not)
    tracking_regular: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # ... regularized

    def regularize(self) -> None:
        """Every fixed-rate stream's stamps with their late delivery taken out (align.regular_stamps)."""
        for table in (self.cameras, self.glove, self.ee, self.joints):
            for entry in table.values():
                entry[0][:] = regular_stamps(np.asarray(entry[0], np.int64)).tolist()
        self.tracking_regular = regular_stamps(np.asarray(self.tracking_t, np.int64))

    def retime_tracking(self, t_ns: np.ndarray) -> np.ndarray:
        """The regularized stamps of tracked frames, looked up by their recorded stamps."""
        recorded = np.asarray(self.tracking_t, np.int64)
        if not len(recorded) or not len(t_ns):
            return np.asarray(t_ns, np.int64)
        idx = np.clip(np.searchsorted(recorded, t_ns), 0, len(recorded) - 1)
        return np.where(recorded[idx] == t_ns, self.tracking_regular[idx], t_ns)


def _read_streams(reader: EpisodeReader, tracker: EpisodeTracker | None = None) -> _Streams:
    """Palm images, glove skeletons, robot poses and joints, by capture time (publish_time); the
    tracking frames go to `tracker` in the same pass (each episode is read once)."""
    meta = reader.meta
    rotations = {
        T.palm_image(d.get("side", ""), d.get("role", "")): int(d.get("rotation", 0))
        for d in meta.devices.values() if d.get("kind") == "palm_camera"
    }
    wanted = set()
    for side in meta.sides:
        wanted |= {T.palm_image(side, r) for r in ("thumb", "pinky")}
        wanted |= {T.glove_skeleton(side), T.robot_ee_pose(side), T.robot_hand_joints(side)}
    if tracker is not None:
        wanted.add(T.TRACKING_IMAGE)
    wanted &= set(reader.topic_counts())
    s = _Streams()
    for m in reader.messages(sorted(wanted)):
        parts = m.topic.strip("/").split("/")
        side, t = parts[0], m.publish_time_ns
        if m.topic == T.TRACKING_IMAGE:
            s.tracking_t.append(t)
            if tracker.wants(t):  # frames beyond the policy rate are not even decoded
                tracker.add(t, m.payload.data)
        elif isinstance(m.payload, JpegImage):
            name = f"{side}_palm_{parts[2]}"
            entry = s.cameras.setdefault(name, ([], [], rotations.get(m.topic, 0)))
            entry[0].append(t)
            entry[1].append(m.payload.data)
        elif isinstance(m.payload, Skeleton):
            g = s.glove.setdefault(side, ([], []))
            g[0].append(t)
            g[1].append(m.payload.positions)
        elif isinstance(m.payload, Pose):
            e = s.ee.setdefault(side, ([], [], []))
            e[0].append(t)
            e[1].append(m.payload.position)
            e[2].append(m.payload.orientation)
        elif isinstance(m.payload, JointPositions):
            j = s.joints.setdefault(side, ([], [], m.payload.names))
            j[0].append(t)
            j[1].append(m.payload.positions)
    return s


OUTLIER = "inconsistent with its neighbours"  # WristTrack.reasons key of the frames wrist_poses rejects


def wrist_poses(track: WristTrack, config: ProcessConfig
                ) -> tuple[WristTrack, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The track with its outlier frames made invalid (trajectory.find_outliers; counted in `reasons`
    like the tracker's own rejections), and its poses (t, p, quat) with every invalid frame filled,
    linear + SLERP, between the first and the last valid frame (outside that span nothing is known)."""
    bad = find_outliers(track.t_ns, track.p, track.quat, track.valid, config.outliers)
    if bad.any():
        p, quat = track.p.copy(), track.quat.copy()
        p[bad], quat[bad] = np.nan, np.nan
        track = replace(track, valid=track.valid & ~bad, p=p, quat=quat,
                        reasons={**track.reasons, OUTLIER: int(bad.sum())})
    p, q, known = fill_gaps(track.t_ns, track.p, track.quat, track.valid)
    return track, (track.t_ns[known], p[known], q[known])


def _reject(outcome: EpisodeOutcome, reason: str) -> EpisodeOutcome:
    outcome.status = REJECTED
    outcome.reasons.append(reason)
    return outcome


def process_episode(path: Path, config: ProcessConfig) -> EpisodeOutcome:
    """Never raises for bad data: a file that cannot be used comes back rejected with the reason."""
    out = EpisodeOutcome(episode_id=Path(path).name.split(".mcap")[0], status=KEPT)
    try:
        with EpisodeReader(path) as reader:
            return _process(reader, config, out)
    except EpisodeReadError as e:
        return _reject(out, f"corrupt or truncated file: {e}")
    except (ValueError, KeyError, IndexError) as e:  # malformed streams of a foreign or damaged file
        return _reject(out, f"unusable data: {type(e).__name__}: {e}")


def _process(reader: EpisodeReader, config: ProcessConfig, out: EpisodeOutcome) -> EpisodeOutcome:
    meta = reader.meta
    out.episode_id = meta.episode_id
    sides = sorted(meta.sides)
    start, end = reader.time_range_ns()
    duration = (end - start) / 1e9
    out.stats.update(embodiment=meta.embodiment, sides=sides, task=meta.task, collector=meta.collector,
                     location=meta.location, duration_s=round(duration, 3))
    th = config.filters.thresholds()  # the verdict shared with the collector's window (contract/quality.py)
    if (short := quality.too_short(duration, th)):
        return _reject(out, short)
    tracker = None
    if meta.embodiment == "human":
        rate = config.policy_hz * config.tracking.poses_per_step
        tracker = EpisodeTracker.for_reader(reader, sides, config.tracking, rate or None)
    streams = _read_streams(reader, tracker)
    streams.regularize()
    f = config.filters
    poses: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}  # side -> t, p, quat (gap-filled, known only)
    joints: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    if meta.embodiment == "human":
        tracks = tracker.finish()
        out.tracks = tracks
        out.stats["tracked_share"] = {}
        for side in sides:
            tr = tracks[side]
            share = float(np.mean(tr.valid)) if len(tr.valid) else 0.0
            out.stats["tracked_share"][side] = round(share, 4)
            if (low := quality.poorly_tracked(side, share, th)):
                out.reasons.append(low)
                continue
            tracks[side], (t_pose, p_pose, q_pose) = wrist_poses(tr, config)  # outlier frames become gaps, filled
            poses[side] = (streams.retime_tracking(t_pose), p_pose, q_pose)
            out.stats.setdefault("wrist_outliers", {})[side] = tracks[side].reasons.get(OUTLIER, 0)
        out.stats["retarget_tip_error_mm"] = {}
        for side in sides:
            if side not in streams.glove:
                out.reasons.append(f"no glove data ({side})")
                continue
            t = np.asarray(streams.glove[side][0], np.int64)
            gap = float(np.max(np.diff(np.concatenate([[start], t, [end]])))) / 1e9
            if (dropout := quality.glove_dropout(side, gap, th)):
                out.reasons.append(dropout)
                continue
            res, summary = retarget_episode(np.stack(streams.glove[side][1]), config.hand, side, config.retarget)
            if summary["median_mm"] is None:
                out.reasons.append(f"no usable glove frame ({side})")
                continue
            out.stats["retarget_tip_error_mm"][side] = {
                "frames": summary["frames"],  # glove frames the figures rest on
                "median": round(summary["median_mm"], 3), "p95": round(summary["p95_mm"], 3),
                "per_finger": {f: round(v["median_mm"], 3) for f, v in summary["per_finger"].items()},
            }
            joints[side] = (t[res.valid], np.asarray(res.q)[res.valid])
    else:
        names = joint_names(config.hand)
        for side in sides:
            if side not in streams.ee or side not in streams.joints:
                out.reasons.append(f"no robot end-effector pose or hand joints ({side})")
                continue
            t, p, q = streams.ee[side]
            poses[side] = (np.asarray(t, np.int64), np.stack(p), np.stack(q))
            jt, jq, jnames = streams.joints[side]
            if tuple(jnames) != tuple(names):
                order = [list(jnames).index(n) for n in names]  # KeyError-free: ValueError if missing
                jq = [np.asarray(v)[order] for v in jq]
            joints[side] = (np.asarray(jt, np.int64), np.stack(jq))
    for side, (_, p, _) in poses.items():
        extent = float(np.ptp(p, axis=0).max()) if len(p) else 0.0
        if extent < f.min_motion_m:
            out.reasons.append(f"no motion: the wrist moved {extent * 100:.1f} cm ({side}; needs {f.min_motion_m * 100:.0f} cm)")
    if out.reasons:
        out.status = REJECTED
        return out
    out = _align(streams, sides, poses, joints, config, out)
    steps = out.arrays["t_ns"]
    frame_t = {s: streams.retime_tracking(tr.t_ns) for s, tr in out.tracks.items()}  # on the steps' clock
    marks = [tracked_steps(frame_t[s], out.tracks[s].valid, steps) if s in out.tracks
             else np.ones(len(steps), bool) for s in sides]
    out.arrays["tracked"] = np.stack(marks, axis=1) if marks else np.zeros((len(steps), 0), bool)
    unfilled = np.ones(len(steps), bool)
    for s, tr in out.tracks.items():
        unfilled &= fillable_steps(frame_t[s], tr.valid, steps, f.max_fill_gap_s)
    out.stats["long_gap_steps"] = int((out.arrays["valid"] & ~unfilled).sum())
    out.arrays["valid"] = out.arrays["valid"] & unfilled
    out.stats["invalid_steps"] = int((~out.arrays["valid"]).sum())
    return out


def tracked_steps(t_frames: np.ndarray, valid: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """Per step: whether the tracking frames it is interpolated between (the last at or before it
    and the next after it, or one frame at its very time) are both tracked, i.e. not gap-filled."""
    t_frames, valid = np.asarray(t_frames, np.int64), np.asarray(valid, bool)
    if not len(t_frames):
        return np.zeros(len(steps), bool)
    j = np.searchsorted(t_frames, steps, side="right")  # frames [j-1, j] bracket each step
    last = len(t_frames) - 1
    before = (j > 0) & valid[np.clip(j - 1, 0, last)]
    exact = before & (t_frames[np.clip(j - 1, 0, last)] == steps)
    after = (j <= last) & valid[np.clip(j, 0, last)]
    return before & (after | exact)


def fillable_steps(t_frames: np.ndarray, valid: np.ndarray, steps: np.ndarray, max_gap_s: float) -> np.ndarray:
    """Per step: False when it lies inside a tracking gap (between two tracked frames) longer than
    `max_gap_s`, where gap filling would invent the motion; True elsewhere."""
    tv = np.asarray(t_frames, np.int64)[np.asarray(valid, bool)]
    if len(tv) < 2:
        return np.ones(len(steps), bool)
    j = np.clip(np.searchsorted(tv, steps, side="right"), 1, len(tv) - 1)  # tracked frames j-1, j bracket it
    inside = (steps >= tv[0]) & (steps <= tv[-1])
    long_gap = (tv[j] - tv[j - 1]) > int(max_gap_s * 1e9)
    at_frame = tv[j - 1] == steps
    return ~(inside & long_gap & ~at_frame)


def _policy_frame(camera: str, index: int, jpeg: bytes, rotation: int, config: ProcessConfig) -> bytes:
    try:
        return policy_image(jpeg, rotation, config.image_size, config.jpeg_quality)
    except ValueError as e:  # say which frame, so the rejection can be checked in the file
        raise ValueError(f"{camera} frame {index}: {e}") from None


def _align(streams: _Streams, sides: list[str], poses, joints, config: ProcessConfig, out: EpisodeOutcome) -> EpisodeOutcome:
    cams = sorted(streams.cameras)
    ranges = [(v[0][0], v[0][-1]) for v in poses.values()] + [(v[0][0], v[0][-1]) for v in joints.values()]
    ranges += [(streams.cameras[c][0][0], streams.cameras[c][0][-1]) for c in cams]
    t0, t1 = max(r[0] for r in ranges), min(r[1] for r in ranges)
    steps = policy_times(int(t0), int(t1), config.policy_hz)
    valid = np.ones(len(steps), bool)
    P, Q, J = [], [], []
    for side in sides:
        pt, pp, pq = poses[side]
        p, q, ok_p = interp_poses(pt, pp, pq, steps)
        jt, jq = joints[side]
        j, ok_j = interp_linear(jt, jq, steps)
        valid &= ok_p & ok_j
        P.append(p)
        Q.append(q)
        J.append(j)
    tol = int(config.image_tolerance_ms * 1e6)
    picks = {}
    for c in cams:
        t_cam = np.asarray(streams.cameras[c][0], np.int64)
        idx, ok = nearest_within(t_cam, steps, tol)
        valid &= ok
        picks[c] = idx
    out.images = {}
    for c in cams:
        _, frames, rotation = streams.cameras[c]
        blobs = [_policy_frame(c, i, frames[i], rotation, config) if v else b"" for i, v in zip(picks[c], valid)]
        out.images[c] = pack(blobs)
    out.arrays = {
        "t_ns": steps, "valid": valid,
        "p": np.stack(P, axis=1), "quat": np.stack(Q, axis=1), "joints": np.stack(J, axis=1),
    }
    out.stats.update(steps=int(len(steps)), invalid_steps=int((~valid).sum()), cameras=cams)
    return out
