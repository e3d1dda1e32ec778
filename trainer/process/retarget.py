"""Glove keypoints -> robot hand joint targets, by optimisation on the hand's kinematics (any URDF).

Mapping (a fixed rule, the same for every user). The robot puts each finger's mid frame and tip
where the human's mid joint and tip are, measured from a base point and scaled per finger:

    target = a_robot[b] + k[f] * R (p_human - a_human[b]),    k[f] = L_robot[f] / L_human[f]

  * p_human: glove nodes in the wrist frame (MID_AND_TIP: the DIP / thumb-IP joint and the tip);
  * b, the base: the finger's own for index..pinky (human: the MCP node; robot: where the finger's
    first own joint axis, the MCP flexion, passes closest to its tip at rest); for the thumb the
    index finger's, so that the thumb sits where it does relative to the knuckle it opposes and a
    pinch stays a pinch (the robot's thumb base is elsewhere than a human's CMC);
  * L_human: summed bone lengths from the finger's base node (thumb: CMC) to its tip, median over
    the episode (bones are rigid); L_robot: the distance from the finger's first own joint axis
    (v1 thumb_cmc, V2 palm_thumb for the thumb) to its tip at the rest pose (straight fingers);
  * R: the fixed rotation from the glove's wrist frame to the robot's base frame. Our hand
    descriptions (trainer/hands) are built with the glove's wrist-frame axes (+x toward the
    fingers, +z out of the back of the hand, +y toward the thumb on a right hand, toward the
    little finger on a left hand), so R = I on both sides and the left mapping is the mirror image
    of the right; the translation of the wrist->base transform cancels out of the formula. Pass
    `wrist_rotation` for a URDF with other axes.
Thumb maps to thumb, index to index, etc.; a human finger the robot lacks (the pinky on LEAP v1) is
ignored.

Solver. Levenberg-Marquardt (per-frame damping, trust region) on the weighted tip and mid position
errors plus quadratic regularisers: toward the rest pose (small) and, for consecutive frames,
toward the previous frame's / the neighbours' solutions. Jacobians are analytic and every frame is
solved in one vectorised batch: each finger's chain is a small dense block, and joints shared by
fingers (the V2 palm fold) are eliminated by a Schur complement. Joint limits hold at every
iteration: a joint at a bound that the step pushes outward is frozen for that step, and the step is
projected (clipped) onto the limits. Seeds come from the nearest pose in a fixed table of sampled
hand poses (per finger, k-d tree), which keeps the local solver out of wrong branches; fingers left
with a large error are restarted from the next-nearest table poses. Consecutive frames (an
episode) are tracked with a warm start from the previous frame, batched over short chunks (see
`Retargeter._track`), then smoothed by a sweep toward the neighbours' mean.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from recorder.format.hardware import FINGERS, MID_AND_TIP, NUM_NODES
from trainer.hands.kinematics import FingerChains, HandModel


@dataclass(frozen=True)
class RetargetConfig:
    """Fixed hyperparameters (the same for every user and episode)."""

    tip_weight: float = 1.0
    mid_weight: float = 0.25  # mid joints shape the finger; tips are what touches objects
    scale_fingers: bool = True  # per-finger length ratio (False: human metres as they are)
    rest_weight: float = 1e-8  # m^2/rad^2: 1 rad from rest costs like 0.1 mm of tip error
    smooth_weight: float = 1e-5  # m^2/rad^2, toward neighbouring frames: 1 rad ~ 3 mm
    iterations: int = 12
    smooth_sweeps: int = 1
    smooth_iterations: int = 3
    track_iterations: int = 6  # per frame when warm-started from the previous frame
    chunk_batch: int = 512  # consecutive frames: chunk length ~ N / this, clipped to [min, max]
    chunk_min: int = 4
    chunk_max: int = 32
    jump_rad: float = 0.2  # a joint jumping this much across a chunk boundary triggers a repair
    damping: float = 1e-3  # initial LM damping, relative to the diagonal of J^T W J
    max_step_rad: float = 0.4  # no joint moves more than this in one iteration (trust region)
    tolerance_rad: float = 1e-5  # a frame stops once its step is smaller (~1 um at a tip)
    restart_error_m: float = 1e-3  # fingers whose weighted error exceeds this are restarted
    restart_iterations: int = 8
    restart_ratio: float = 4.0  # ... and this many times the finger's median error in the batch
    restart_table_seeds: int = 3  # next-nearest table poses tried per failing finger
    polish_iterations: int = 4
    table_log2: int = 13  # 8192 sampled poses seed the solver


@dataclass
class RetargetResult:
    q: np.ndarray  # (N, J) joint targets in the hand's command order, always within limits
    tip_error_m: np.ndarray  # (N, F) fingertip distance to its target (robot base frame, metres)
    mid_error_m: np.ndarray  # (N, F) mid-frame distance to its target (NaN where no mid frame)
    fingers: tuple[str, ...]
    valid: np.ndarray  # (N,) False where the input frame was unusable (q copied from a neighbour)
    targets: np.ndarray = field(repr=False)  # (N, F, 2, 3) [mid, tip] targets in the base frame


def _chol_solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve a x = b for SPD a (k, k, ...) and b (k, m, ...), vectorised over the trailing axes."""
    k = a.shape[0]
    low = [[None] * k for _ in range(k)]
    for j in range(k):
        d = a[j, j] - sum(low[j][i] ** 2 for i in range(j))
        low[j][j] = np.sqrt(np.maximum(d, 1e-30))
        for r in range(j + 1, k):
            low[r][j] = (a[r, j] - sum(low[r][i] * low[j][i] for i in range(j))) / low[j][j]
    y = [None] * k
    for r in range(k):
        y[r] = (b[r] - sum(low[r][i] * y[i] for i in range(r))) / low[r][r]
    x = [None] * k
    for r in reversed(range(k)):
        x[r] = (y[r] - sum(low[i][r] * x[i] for i in range(r + 1, k))) / low[r][r]
    return np.stack(x)


class Retargeter:
    """Retarget glove skeletons (or robot-frame targets) to one robot hand."""

    def __init__(self, hand: HandModel, config: RetargetConfig | None = None,
                 wrist_rotation: np.ndarray | None = None, rest: np.ndarray | None = None) -> None:
        self.hand, self.config = hand, config or RetargetConfig()
        self.fingers = tuple(f for f in hand.fingers if f in MID_AND_TIP)
        self.chains: FingerChains = hand.chains(self.fingers)
        self._tables: tuple[np.ndarray, list] | None = None
        self.rotation = np.eye(3) if wrist_rotation is None else np.asarray(wrist_rotation, float)
        self.rest = hand.clip(np.zeros(hand.num_joints) if rest is None else np.asarray(rest, float))
        ch, F = self.chains, len(self.fingers)
        self.lower, self.upper = hand.lower[:, None], hand.upper[:, None]
        self.weights = np.empty((2, 1, F, 1))  # per point [mid, tip] and finger
        self.weights[0, 0, :, 0] = self.config.mid_weight * ch.has_mid
        self.weights[1] = self.config.tip_weight
        # Own vs shared columns (FingerChains puts each finger's own joints first): a joint that
        # moves more than one finger is solved for by elimination (Schur complement).
        self.n_own, self.n_sh = ch.num_own, ch.num_cols - ch.num_own
        self.shared = ch.shared_joints
        own = ch.cols[: self.n_own]
        self.own_pad = own < 0
        self.own_global = np.where(self.own_pad, 0, own)
        sh = ch.cols[self.n_own:]
        self.sh_onehot = (sh[:, :, None] == self.shared[None, None, :]).astype(float)  # (S, F, n_shared)
        # Robot anchors and finger lengths at rest (see the module docstring).
        pts, _ = ch.evaluate(self.rest[:, None], jacobian=False, exact=True)
        self.robot_tip_rest = pts[1, :, :, 0].T  # (F, 3)
        self.rest_points = pts[..., 0]  # (2, 3, F)
        self.robot_anchor = np.zeros((F, 3))
        for f in range(F):
            level = int(np.flatnonzero(ch.col_of_level[:, f] == 0)[0])  # first own joint
            a, o = self._joint_line(level, f)
            tip = self.robot_tip_rest[f]
            self.robot_anchor[f] = o + np.dot(tip - o, a) * a
        self.robot_length = np.linalg.norm(self.robot_tip_rest - self.robot_anchor, axis=1)
        # Whose base each finger is measured from: its own, except the thumb, which is placed
        # relative to the index knuckle (the finger it opposes) so that pinches stay pinches.
        self.anchor_finger = np.array([self.fingers.index("index") if f == "thumb" and "index" in self.fingers
                                       else i for i, f in enumerate(self.fingers)])

    def _joint_line(self, level: int, f: int) -> tuple[np.ndarray, np.ndarray]:
        """World axis and a point on it of chain joint `level` of finger f at the rest pose."""
        m, ch = self.hand, self.chains
        u = m.expand(self.rest[None])
        poses = m.link_transforms(u)
        joint = m.movable[ch.urdf[level, f]]
        frame = poses[joint.parent][0] @ joint.origin
        return frame[:3, :3] @ joint.axis, frame[:3, 3]

    # ------------------------------------------------------------------ mapping
    def human_lengths(self, keypoints: np.ndarray) -> np.ndarray:
        """(F,) per finger: summed bone lengths from its base node to the tip, median over frames
        (bones are rigid, so any pose measures them)."""
        out = np.full(len(self.fingers), np.nan)
        for i, f in enumerate(self.fingers):
            nodes = self._human_chain(f)
            length = np.linalg.norm(np.diff(keypoints[:, nodes], axis=1), axis=-1).sum(1)
            if np.isfinite(length).any():
                out[i] = np.nanmedian(length)
        return out

    @staticmethod
    def _human_chain(finger: str) -> list[int]:
        nodes = FINGERS[finger]
        return list(nodes) if finger == "thumb" else list(nodes[1:])  # CMC.. / MCP..tip

    def map_keypoints(self, keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Glove keypoints (N, 25, 3), wrist frame, metres -> targets (N, F, 2, 3) [mid, tip] in
        the robot base frame, and the per-finger scale k (F,)."""
        kp = np.asarray(keypoints, dtype=float)
        if kp.ndim != 3 or kp.shape[1:] != (NUM_NODES, 3):
            raise ValueError(f"keypoints must be (N, {NUM_NODES}, 3), got {kp.shape}")
        scale = self.robot_length / self.human_lengths(kp) if self.config.scale_fingers \
            else np.ones(len(self.fingers))
        targets = np.zeros((kp.shape[0], len(self.fingers), 2, 3))
        for i, f in enumerate(self.fingers):
            a = self.anchor_finger[i]
            base = kp[:, FINGERS[self.fingers[a]][1] if a != i else self._human_chain(f)[0]]
            for j, node in enumerate(MID_AND_TIP[f]):
                targets[:, i, j] = self.robot_anchor[a] + scale[i] * (kp[:, node] - base) @ self.rotation.T
        return targets, scale

    def retarget(self, keypoints: np.ndarray, q_init: np.ndarray | None = None,
                 temporal: bool = True) -> RetargetResult:
        """Glove keypoints (N, 25, 3) of one episode, in order -> joint targets (see solve)."""
        targets, _ = self.map_keypoints(keypoints)
        return self.solve(targets, q_init=q_init, temporal=temporal)

    # ------------------------------------------------------------------ solver
    def solve(self, targets: np.ndarray, q_init: np.ndarray | None = None,
              temporal: bool = True) -> RetargetResult:
        """Targets (N, F, 2, 3) [mid, tip] in the robot base frame -> RetargetResult.

        `temporal`: the frames are consecutive (an episode): tracked with warm starts and smoothed.
        Otherwise they are solved independently. Without `q_init` ((J,) or (N, J), e.g. the last
        solution of the previous part of a stream) frames are seeded from the pose table."""
        cfg = self.config
        targets = np.asarray(targets, dtype=float)
        n = targets.shape[0]
        valid = np.isfinite(targets).all(axis=(1, 2, 3))
        tgt = np.ascontiguousarray(targets.transpose(2, 3, 1, 0))  # (2, 3, F, N)
        tgt[..., ~valid] = self.rest_points[..., None]  # placeholders; such frames are filled later
        init = None if q_init is None else np.ascontiguousarray(np.broadcast_to(
            self.hand.clip(np.asarray(q_init, float)), (n, self.hand.num_joints)).T)
        if temporal and n > 2:
            q = self._restart(self._track(tgt, valid, init), tgt, valid)  # frames tracking lost
            if cfg.smooth_weight > 0:
                q = self._smooth(q, tgt)
        else:
            q = self._table_seed(tgt, 0) if init is None else init
            q = self._lm(q, tgt, np.zeros((0,) + q.shape), cfg.iterations)
            if n:
                q = self._restart(q, tgt, valid)
        q = self._fill_invalid(q, valid)
        pts, _ = self.chains.evaluate(q, jacobian=False, exact=True)
        err = np.linalg.norm(pts - tgt, axis=1)  # (2, F, N)
        err[:, :, ~valid] = np.nan
        mid_err = np.where(self.chains.has_mid[:, None], err[0], np.nan)
        return RetargetResult(q=np.clip(q.T, self.hand.lower, self.hand.upper), tip_error_m=err[1].T,
                              mid_error_m=mid_err.T, fingers=self.fingers, valid=valid, targets=targets)

    # ------------------------------------------------------------------ seeds
    def _table(self) -> tuple[np.ndarray, list]:
        """Sampled hand poses (uniform in the joint box, fixed seed) and, per finger, a k-d tree
        over the [mid, tip] positions they produce. Built once per Retargeter (~20 ms)."""
        if self._tables is None:
            from scipy.spatial import cKDTree

            rng = np.random.default_rng(0)  # fixed: the same table every run
            poses = self.hand.random_q(2 ** self.config.table_log2, rng)
            pts, _ = self.chains.evaluate(np.ascontiguousarray(poses.T), jacobian=False, exact=True)
            feats = pts * (self.weights > 0)  # (2, 3, F, M): mid and tip count alike here
            trees = [cKDTree(feats[:, :, f].reshape(6, -1).T) for f in range(len(self.fingers))]
            self._tables = (poses, trees)
        return self._tables

    def _table_seed(self, tgt: np.ndarray, rank: int, q: np.ndarray | None = None,
                    fingers: np.ndarray | None = None) -> np.ndarray:
        """q (J, N) whose finger columns come from each finger's `rank`-th nearest table pose
        (only where `fingers` (F, N) is True, else from q). A joint shared by several fingers
        takes the median of their suggestions."""
        poses, trees = self._table()
        F, n = len(self.fingers), tgt.shape[-1]
        out = np.repeat(self.rest[:, None], n, axis=1) if q is None else q.copy()
        feats = tgt * (self.weights > 0)
        votes: dict[int, list[np.ndarray]] = {}
        for f in range(F):
            sel = np.arange(n) if fingers is None else np.flatnonzero(fingers[f])
            if not len(sel):
                continue
            _, idx = trees[f].query(feats[:, :, f, sel].reshape(6, -1).T, k=rank + 1)
            pose = poses[idx if rank == 0 else idx[:, rank]]  # (n_sel, J)
            for c in self.chains.cols[:, f]:
                if c < 0:
                    continue
                if c in self.shared:
                    full = np.full(n, np.nan)
                    full[sel] = pose[:, c]
                    votes.setdefault(int(c), []).append(full)
                else:
                    out[c, sel] = pose[:, c]
        for c, v in votes.items():
            v = np.stack(v)
            has = np.isfinite(v).any(0)
            out[c, has] = np.nanmedian(v[:, has], axis=0)
        return out

    def _cost(self, pts: np.ndarray, tgt: np.ndarray, q: np.ndarray, priors: np.ndarray) -> np.ndarray:
        e = pts - tgt
        cost = (self.weights * e * e).sum(axis=(0, 1, 2))
        d = q - self.rest[:, None]
        cost += self.config.rest_weight * (d * d).sum(0)
        for prior in priors:
            d = q - prior
            cost += self.config.smooth_weight * (d * d).sum(0)
        return cost

    def _lm(self, q: np.ndarray, tgt: np.ndarray, priors: np.ndarray, iterations: int) -> np.ndarray:
        """Levenberg-Marquardt from q (J, N); priors (0|1, J, N) pull toward given poses.

        Frames leave the batch once converged (a step below tolerance_rad, or damping at its
        ceiling), so the last iterations only pay for the frames still moving."""
        cfg, ch = self.config, self.chains
        q = q.copy()
        if q.shape[1] == 0 or iterations <= 0:
            return q
        idx = np.arange(q.shape[1])
        qa, ta, pa = q, tgt, priors
        pts, jac = ch.evaluate(qa)
        cost = self._cost(pts, ta, qa, pa)
        lam = np.full(len(idx), cfg.damping)
        reg = cfg.rest_weight + cfg.smooth_weight * len(priors)
        for it in range(iterations):
            step = self._step(qa, pts, jac, ta, pa, lam, reg)
            big = np.abs(step).max(0)
            step = step * np.minimum(1.0, cfg.max_step_rad / np.maximum(big, 1e-300))  # trust region
            q_new = np.clip(qa - step, self.lower, self.upper)
            pts_new, jac_new = ch.evaluate(q_new)
            cost_new = self._cost(pts_new, ta, q_new, pa)
            better = cost_new <= cost
            qa = np.where(better, q_new, qa)
            pts = np.where(better, pts_new, pts)
            jac = np.where(better, jac_new, jac)
            cost = np.where(better, cost_new, cost)
            lam = np.where(better, np.maximum(lam * 0.3, 1e-9), lam * 10.0)
            moved = np.abs(step).max(0)
            done = (moved < cfg.tolerance_rad) | (lam > 1e4)  # converged, or stuck
            if it == iterations - 1 or done.all():
                q[:, idx] = qa
                break
            if done.any():
                q[:, idx[done]] = qa[:, done]
                keep = ~done
                idx, qa, ta, pa = idx[keep], qa[:, keep], ta[..., keep], pa[..., keep]
                pts, jac, cost, lam = pts[..., keep], jac[..., keep], cost[keep], lam[keep]
        return q

    def _step(self, q: np.ndarray, pts: np.ndarray, jac: np.ndarray, tgt: np.ndarray,
              priors: np.ndarray, lam: np.ndarray, reg: float) -> np.ndarray:
        """One damped Gauss-Newton step (J, N), to subtract from q: each finger's own joints form a
        small dense block; joints shared by fingers are eliminated with a Schur complement."""
        cfg = self.config
        o = self.n_own
        wj = self.weights[:, :, None] * jac  # (2, 3, C, F, N)
        h = np.einsum("pxcfn,pxdfn->cdfn", wj, jac)  # (C, C, F, N)
        g = np.einsum("pxcfn,pxfn->cfn", wj, pts - tgt)  # (C, F, N)
        grad_reg = cfg.rest_weight * (q - self.rest[:, None])
        for prior in priors:
            grad_reg = grad_reg + cfg.smooth_weight * (q - prior)
        own_sel = ~self.own_pad
        g_o, g_s = g[:o], g[o:]
        # Full gradient per joint, to freeze joints at a bound that descent pushes outward.
        gq = grad_reg.copy()
        gq[self.own_global[own_sel]] += g_o[own_sel]
        if self.n_sh:
            gq[self.shared] += np.einsum("ifa,ifn->an", self.sh_onehot, g_s)
        free = ~(((q <= self.lower) & (gq > 0)) | ((q >= self.upper) & (gq < 0)))
        own_keep = np.where(own_sel[..., None], free[self.own_global], False).astype(float)  # (O, F, N)
        # Own block: damped (Marquardt), regularised; padding and frozen joints -> identity rows.
        a_oo = h[:o, :o] * own_keep[:, None] * own_keep[None, :]
        idx = np.arange(o)
        a_oo[idx, idx] += (h[idx, idx] * lam + reg) * own_keep + (1.0 - own_keep)
        g_o = (g_o + grad_reg[self.own_global]) * own_keep
        step = np.zeros_like(q)
        if not self.n_sh:
            x = _chol_solve(a_oo, g_o[:, None])[:, 0]
        else:
            sh_keep = (self.sh_onehot.sum(-1)[..., None] * free[self.shared][
                self.sh_onehot.argmax(-1)])  # (S, F, N)
            a_os = h[:o, o:] * own_keep[:, None] * sh_keep[None, :]
            a_ss = h[o:, o:] * sh_keep[:, None] * sh_keep[None, :]
            sol = _chol_solve(a_oo, np.concatenate([g_o[:, None], a_os], axis=1))  # (O, 1+S, F, N)
            x_g, x_s = sol[:, 0], sol[:, 1:]
            red = a_ss - np.einsum("oifn,ojfn->ijfn", a_os, x_s)
            red_g = g_s * sh_keep - np.einsum("oifn,ofn->ifn", a_os, x_g)
            p = self.sh_onehot
            big = np.einsum("ifa,jfb,ijfn->abn", p, p, red)
            diag = np.einsum("ifa,iifn->an", p, a_ss)
            rhs = np.einsum("ifa,ifn->an", p, red_g)
            keep = free[self.shared].astype(float)
            rhs = (rhs + grad_reg[self.shared]) * keep
            ns = len(self.shared)
            big[np.arange(ns), np.arange(ns)] += (diag * lam + reg) * keep + (1.0 - keep)
            d_s = _chol_solve(big, rhs[:, None])[:, 0]  # (n_shared, N)
            x = x_g - np.einsum("oifn,ifa,an->ofn", x_s, p, d_s)
            step[self.shared] = d_s
        step[self.own_global[own_sel]] = x[own_sel]
        return step

    def _finger_cost(self, q: np.ndarray, tgt: np.ndarray) -> np.ndarray:
        """(F, N) weighted squared [mid, tip] error per finger."""
        pts, _ = self.chains.evaluate(q, jacobian=False)
        e = pts - tgt
        return (self.weights * e * e).sum(axis=(0, 1))

    def _restart(self, q: np.ndarray, tgt: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """Fingers left with a large error are re-solved from the next-nearest table poses; each
        finger keeps its best result. Large means above restart_error_m and above restart_ratio
        times that finger's median over the batch: a human pose that the robot cannot reach
        leaves every frame with some error, which no restart removes."""
        cfg = self.config
        err = np.sqrt(self._finger_cost(q, tgt) / cfg.tip_weight)  # (F, N), metres of tip error
        typical = np.median(err[:, valid], axis=1, keepdims=True) if valid.any() else 0.0
        bad_f = (err > cfg.restart_error_m) & (err > cfg.restart_ratio * typical) & valid
        frames = np.flatnonzero(bad_f.any(0))
        if not len(frames):
            return q
        sub_t, sub_q, sub_bad = tgt[..., frames], q[:, frames], bad_f[:, frames]
        seeds = [self._table_seed(sub_t, r, sub_q, sub_bad) for r in range(1, cfg.restart_table_seeds + 1)]
        q = q.copy()
        q[:, frames] = self._best_of(sub_q, seeds, sub_t, cfg.restart_iterations)
        return q

    # ------------------------------------------------------------------ episodes
    def _track(self, tgt: np.ndarray, valid: np.ndarray, init: np.ndarray | None) -> np.ndarray:
        """Consecutive frames: warm start from the previous frame, batched over chunks.

        The episode is cut into chunks of L frames. Their first frames are solved as one batch
        (table seeds, restarts); then step k solves frame k of every chunk at once, starting from
        frame k-1's solution. Where a chunk's first frame lands on another branch than the end of
        the chunk before (a jump at the boundary), the chunk is tracked again from that end, and
        backward from the next chunk's start, keeping per finger what costs least."""
        cfg = self.config
        n = tgt.shape[-1]
        size = int(np.clip(n // cfg.chunk_batch, cfg.chunk_min, cfg.chunk_max))
        starts = np.arange(0, n, size)
        q = np.zeros((self.hand.num_joints, n))
        none = np.zeros((0, self.hand.num_joints, len(starts)))
        seed = self._table_seed(tgt[..., starts], 0) if init is None else init[:, starts]
        q[:, starts] = self._restart(self._lm(seed, tgt[..., starts], none, cfg.iterations),
                                     tgt[..., starts], valid[starts])
        q = self._sweep(q, tgt, valid, starts, size, q[:, starts], forward=True)
        for forward in (True, False):  # repair chunk boundaries
            if forward:
                prev, first = starts[1:] - 1, starts[1:]
            else:
                prev, first = np.minimum(starts[1:], n - 1), starts[1:] - 1
            jump = np.abs(q[:, first] - q[:, prev]).max(0) > cfg.jump_rad
            if not jump.any():
                continue
            chunks = np.flatnonzero(jump) + (1 if forward else 0)
            alt = self._sweep(q.copy(), tgt, valid, starts[chunks], size, q[:, prev[jump]], forward)
            q = self._pick_chunks(q, alt, tgt, starts[chunks], size, n)
        return q

    def _sweep(self, q: np.ndarray, tgt: np.ndarray, valid: np.ndarray, starts: np.ndarray, size: int,
               seed: np.ndarray, forward: bool) -> np.ndarray:
        """Track through chunks [start, start + size): forward from `seed` at the first frame (which
        is re-solved) or backward from `seed` at the last frame."""
        cfg = self.config
        n = tgt.shape[-1]
        ends = np.minimum(starts + size, n)
        for k in range(size):
            frames = starts + k if forward else ends - 1 - k
            live = (frames < ends) if forward else (frames >= starts)
            frames = frames[live]
            if not len(frames):
                break
            if k == 0:
                s = seed[:, live]
            else:
                s = q[:, frames - 1] if forward else q[:, frames + 1]
                lost = ~valid[frames - 1] if forward else ~valid[frames + 1]
                if lost.any():  # after a gap in the data, start afresh from the table
                    s = s.copy()
                    s[:, lost] = self._table_seed(tgt[..., frames[lost]], 0)
            s = np.ascontiguousarray(s)
            # Smoothness toward the previous frame's solution (none for a chunk's first frame).
            prior = np.zeros((0,) + s.shape) if k == 0 else s[None]
            q[:, frames] = self._lm(s, tgt[..., frames], prior, cfg.track_iterations)
        return q

    def _pick_chunks(self, q: np.ndarray, alt: np.ndarray, tgt: np.ndarray, starts: np.ndarray,
                     size: int, n: int) -> np.ndarray:
        """Per chunk and finger, keep the version (q or alt) with the lower cost: data over the
        chunk plus smoothness across its two boundaries (against q's neighbouring frames)."""
        cfg = self.config
        ends = np.minimum(starts + size, n)
        frames = np.concatenate([np.arange(a, b) for a, b in zip(starts, ends)])
        offsets = np.concatenate([[0], np.cumsum(ends - starts)[:-1]])
        costs = []
        for cand in (q, alt):
            data = np.add.reduceat(self._finger_cost(cand[:, frames], tgt[..., frames]), offsets, axis=1)
            jumps = np.where(starts > 0, (cand[:, starts] - q[:, np.maximum(starts - 1, 0)]) ** 2, 0.0)
            jumps += np.where(ends < n, (cand[:, ends - 1] - q[:, np.minimum(ends, n - 1)]) ** 2, 0.0)
            own = np.where(self.own_pad[..., None], 0.0, jumps[self.own_global]).sum(0)  # (F, chunks)
            costs.append(data + cfg.smooth_weight * own)
        better = costs[1] < costs[0]  # (F, chunks)
        out = q.copy()
        for i, (a, b) in enumerate(zip(starts, ends)):
            for f in np.flatnonzero(better[:, i]):
                own = self.own_global[~self.own_pad[:, f], f]
                out[own, a:b] = alt[own, a:b]
            if len(self.shared) and better[:, i].sum() * 2 > better.shape[0]:
                out[self.shared, a:b] = alt[self.shared, a:b]
        return out

    def _smooth(self, q: np.ndarray, tgt: np.ndarray) -> np.ndarray:
        """Sweeps pulling every frame toward the mean of its neighbours' solutions."""
        cfg = self.config
        for _ in range(cfg.smooth_sweeps):
            q = self._lm(q, tgt, self._neighbour_mean(q)[None], cfg.smooth_iterations)
        return q

    def _best_of(self, q: np.ndarray, seeds: list[np.ndarray], tgt: np.ndarray, iterations: int) -> np.ndarray:
        """Solve from every seed; each finger keeps its best result, joints shared by fingers come
        from the best whole-hand result; then polish."""
        cfg = self.config
        none = np.zeros((0,) + q.shape)
        best_q = q.copy()
        best = self._finger_cost(q, tgt)
        best_total = best.sum(0)
        for seed in seeds:
            cand = self._lm(np.ascontiguousarray(seed), tgt, none, iterations)
            cost = self._finger_cost(cand, tgt)
            for f in range(len(self.fingers)):
                better = cost[f] < best[f]
                own = self.own_global[~self.own_pad[:, f], f]
                best_q[own] = np.where(better, cand[own], best_q[own])
                best[f] = np.where(better, cost[f], best[f])
            if len(self.shared):
                total = cost.sum(0)
                take = total < best_total
                best_q[self.shared] = np.where(take, cand[self.shared], best_q[self.shared])
                best_total = np.minimum(total, best_total)
        return self._lm(best_q, tgt, none, cfg.polish_iterations)

    @staticmethod
    def _neighbour_mean(q: np.ndarray) -> np.ndarray:
        prev = np.concatenate([q[:, :1], q[:, :-1]], axis=1)
        nxt = np.concatenate([q[:, 1:], q[:, -1:]], axis=1)
        return 0.5 * (prev + nxt)

    def _fill_invalid(self, q: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """Frames without usable input take the nearest valid frame's solution (rest if none)."""
        if valid.all():
            return q
        if not valid.any():
            return np.repeat(self.rest[:, None], q.shape[1], axis=1)
        idx = np.flatnonzero(valid)
        pos = np.clip(np.searchsorted(idx, np.arange(q.shape[1])), 0, len(idx) - 1)
        left = idx[np.maximum(pos - 1, 0)]
        right = idx[pos]
        here = np.arange(q.shape[1])
        nearest = np.where(np.abs(here - left) <= np.abs(right - here), left, right)
        return q[:, nearest]


def fingertip_error_summary(result: RetargetResult) -> dict:
    """Per-episode fingertip error (robot base frame, after scaling and mapping), for the report:
    median / p95 / max over frames and fingers, in mm, per finger and overall."""
    err = result.tip_error_m[result.valid] * 1e3
    out: dict = {"frames": int(result.valid.sum())}
    if not err.size:
        return out | {"median_mm": None, "p95_mm": None, "max_mm": None, "per_finger": {}}
    out |= {"median_mm": float(np.median(err)), "p95_mm": float(np.percentile(err, 95)),
            "max_mm": float(err.max())}
    out["per_finger"] = {f: {"median_mm": float(np.median(err[:, i])),
                             "p95_mm": float(np.percentile(err[:, i], 95))}
                         for i, f in enumerate(result.fingers)}
    return out


@lru_cache(maxsize=8)
def retargeter(hand: str, side: str, config: RetargetConfig | None = None) -> Retargeter:
    """A shared Retargeter per (hand, side, config): its pose table is built once per process."""
    return Retargeter(HandModel.load(hand, side), config)


def retarget_episode(keypoints: np.ndarray, hand: str, side: str,
                     config: RetargetConfig | None = None) -> tuple[RetargetResult, dict]:
    """For the pipeline: one episode's glove keypoints (N, 25, 3), in order -> (result, summary)."""
    result = retargeter(hand, side, config).retarget(keypoints)
    return result, fingertip_error_summary(result)
