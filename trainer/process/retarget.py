"""Glove keypoints -> robot hand joint targets, by optimisation on the hand's kinematics (any URDF).

Mapping (fixed rule, the same for every user). Per finger f the robot should put its mid frame and
fingertip where the human's mid joint and tip are, measured from the finger's base and scaled by
the ratio of finger lengths:

    target = a_robot[f] + k[f] * R (p_human - a_human[f]),    k[f] = L_robot[f] / L_human[f]

  * p_human: glove nodes in the wrist frame (MID_AND_TIP: the DIP / thumb-IP joint and the tip);
  * a_human: the finger's base node (MCP for the fingers, CMC for the thumb); L_human: the sum of
    the bone lengths from there to the tip, median over the episode's frames (bones are rigid);
  * a_robot: where the finger's first own joint axis (the first joint that moves only this finger:
    MCP flexion; v1 thumb_cmc, V2 palm_thumb) passes closest to the fingertip, at the rest pose;
    L_robot: the distance from there to the fingertip at the rest pose (fingers straight);
  * R: the fixed rotation from the glove's wrist frame to the robot's base frame. Our hand
    descriptions (trainer/hands) are built with the glove's wrist-frame axes (+x toward the
    fingers, +z out of the back of the hand, +y toward the thumb on a right hand, toward the
    little finger on a left hand), so R = I on both sides and the left mapping is the mirror image
    of the right. The translation of the wrist->base transform cancels out of the formula above.
    Pass `wrist_rotation` for a URDF with other axes.
Thumb maps to thumb, index to index, etc.; a human finger the robot lacks (the pinky on LEAP v1) is
ignored. Anchoring each finger at its own base keeps each finger's posture (curl, spread) and its
reach; what it does not preserve exactly is where thumb and fingers meet in a pinch, because the
robot's thumb base sits elsewhere relative to its knuckles than a human's.

Solver. Damped least squares (Levenberg-Marquardt, per-frame damping) on the weighted tip and mid
position errors plus two quadratic regularisers: toward the rest pose (small) and, in the temporal
sweep, toward the mean of the neighbouring frames' solutions. Jacobians are analytic; all frames of
an episode are solved together as one batch and each finger's chain is a small dense block, with
joints shared between fingers (the V2 palm fold) eliminated by a Schur complement. Joint limits are
kept every iteration: a joint at a bound that the step would push outward is frozen for that step,
and the step is projected (clipped) onto the limits. Frames whose fingertip error stays large are
restarted from their neighbours' solutions (a warm start from the previous and the next frame) and
from fixed seeds, keeping the best; then `smooth_sweeps` sweeps pull each frame toward its
neighbours.
"""
from __future__ import annotations

from dataclasses import dataclass, field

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
    smooth_weight: float = 1e-6  # m^2/rad^2, toward the neighbours' mean: 1 rad ~ 1 mm
    iterations: int = 12
    smooth_sweeps: int = 1
    smooth_iterations: int = 3
    damping: float = 1e-3  # initial LM damping, relative to the diagonal of J^T W J
    max_step_rad: float = 0.4  # no joint moves more than this in one iteration (trust region)
    tolerance_rad: float = 1e-6  # a frame stops once its step is smaller
    seed_fraction: float = 0.25  # first guess between rest (0) and mid-range (1)
    restart_error_m: float = 1e-3  # frames whose worst fingertip error exceeds this are restarted
    restart_iterations: int = 12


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
        self.rotation = np.eye(3) if wrist_rotation is None else np.asarray(wrist_rotation, float)
        self.rest = hand.clip(np.zeros(hand.num_joints) if rest is None else np.asarray(rest, float))
        lo, hi = hand.lower, hand.upper
        self.middle = np.clip(0.5 * (np.where(np.isfinite(lo), lo, -np.pi) + np.where(np.isfinite(hi), hi, np.pi)),
                              lo, hi)
        # First guess: a quarter of the way from rest to mid-range; a straight finger (the usual
        # rest pose) is a singular configuration where Gauss-Newton steps are meaningless.
        self.seed = hand.clip(self.rest + self.config.seed_fraction * (self.middle - self.rest))
        ch, F = self.chains, len(self.fingers)
        self.lower, self.upper = hand.lower[:, None], hand.upper[:, None]
        self.weights = np.empty((2, 1, F, 1))  # per point [mid, tip] and finger
        self.weights[0, 0, :, 0] = self.config.mid_weight * ch.has_mid
        self.weights[1] = self.config.tip_weight
        # Own vs shared columns: a joint that moves more than one finger is solved by elimination.
        uses = np.bincount(ch.cols[ch.cols >= 0], minlength=hand.num_joints)
        self.shared = np.flatnonzero(uses > 1)
        shared_pos = {int(g): i for i, g in enumerate(self.shared)}
        cols = ch.cols
        is_shared = np.isin(cols, self.shared) & (cols >= 0)
        own_n, sh_n = (~is_shared & (cols >= 0)).sum(0), is_shared.sum(0)
        self.n_own, self.n_sh = int(own_n.max()), int(sh_n.max())
        self.own_local = np.zeros((self.n_own, F), int)  # local column of each own slot
        self.own_pad = np.ones((self.n_own, F), bool)
        self.own_global = np.zeros((self.n_own, F), int)
        self.sh_local = np.zeros((self.n_sh, F), int)
        self.sh_pad = np.ones((self.n_sh, F), bool)
        self.sh_index = np.zeros((self.n_sh, F), int)  # position in self.shared
        for f in range(F):
            own = [c for c in range(ch.num_cols) if cols[c, f] >= 0 and not is_shared[c, f]]
            sh = [c for c in range(ch.num_cols) if is_shared[c, f]]
            for i, c in enumerate(own):
                self.own_local[i, f], self.own_pad[i, f], self.own_global[i, f] = c, False, cols[c, f]
            for i, c in enumerate(sh):
                self.sh_local[i, f], self.sh_pad[i, f] = c, False
                self.sh_index[i, f] = shared_pos[int(cols[c, f])]
        self.moved = np.zeros(hand.num_joints, bool)
        self.moved[cols[cols >= 0]] = True
        # Robot anchors and finger lengths at rest (see the module docstring).
        pts, _ = ch.evaluate(self.rest[:, None], jacobian=False, exact=True)
        self.robot_tip_rest = pts[1, :, :, 0].T  # (F, 3)
        self.robot_anchor = np.zeros((F, 3))
        for f in range(F):
            level = int(np.flatnonzero(~is_shared[:, f] & (cols[:, f] >= 0))[0])
            level = int(np.flatnonzero(ch.col_of_level[:, f] == level)[0])
            a, o = self._joint_line(level, f)
            tip = self.robot_tip_rest[f]
            self.robot_anchor[f] = o + np.dot(tip - o, a) * a
        self.robot_length = np.linalg.norm(self.robot_tip_rest - self.robot_anchor, axis=1)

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
        """(F,) per finger: bone lengths from the base node to the tip, median over frames."""
        out = np.zeros(len(self.fingers))
        for i, f in enumerate(self.fingers):
            nodes = self._human_chain(f)
            bones = np.linalg.norm(np.diff(keypoints[:, nodes], axis=1), axis=-1).sum(1)
            out[i] = np.nanmedian(bones) if np.isfinite(bones).any() else np.nan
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
            base = kp[:, self._human_chain(f)[0]]
            for j, node in enumerate(MID_AND_TIP[f]):
                targets[:, i, j] = self.robot_anchor[i] + scale[i] * (kp[:, node] - base) @ self.rotation.T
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

        `q_init` (J,) or (N, J) seeds the first pass (e.g. the last solution of the previous chunk);
        `temporal` says the frames are consecutive (restart seeds from neighbours, smoothing)."""
        cfg = self.config
        targets = np.asarray(targets, dtype=float)
        n = targets.shape[0]
        valid = np.isfinite(targets).all(axis=(1, 2, 3))
        tgt = np.ascontiguousarray(np.nan_to_num(targets).transpose(2, 3, 1, 0))  # (2, 3, F, N)
        q0 = np.broadcast_to(self.seed if q_init is None else self.hand.clip(np.asarray(q_init, float)),
                             (n, self.hand.num_joints))
        q = np.ascontiguousarray(q0.T)
        zero = np.zeros((0,) + q.shape)
        q = self._lm(q, tgt, zero, cfg.iterations)
        if n:
            q = self._fill_invalid(self._restart(q, tgt, valid, temporal), valid)
            if temporal and cfg.smooth_weight > 0 and n > 2:
                for _ in range(cfg.smooth_sweeps):
                    q = self._lm(q, tgt, self._neighbour_mean(q, valid)[None], cfg.smooth_iterations)
        q = self._fill_invalid(q, valid)
        pts, _ = self.chains.evaluate(q, jacobian=False, exact=True)
        err = np.linalg.norm(pts - tgt, axis=1)  # (2, F, N)
        err[:, :, ~valid] = np.nan
        mid_err = np.where(self.chains.has_mid[:, None], err[0], np.nan)
        return RetargetResult(q=np.clip(q.T, self.hand.lower, self.hand.upper), tip_error_m=err[1].T,
                              mid_error_m=mid_err.T, fingers=self.fingers, valid=valid, targets=targets)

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

        Frames leave the batch once converged (an accepted step below tolerance_rad, or damping
        at its ceiling), so the last iterations only pay for the frames still moving."""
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
            done = (better & (moved < cfg.tolerance_rad)) | (lam > 1e4)
            if getattr(self, "_debug", False): print(it, len(idx), int(done.sum()), "acc", better.mean().round(3), "cost pct", np.percentile(np.sqrt(cost), [50, 90, 99]).round(6), "lam", np.median(lam))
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
        """One damped Gauss-Newton step (J, N) to subtract from q, per-finger blocks + Schur."""
        cfg, ch = self.config, self.chains
        F, n = len(self.fingers), q.shape[1]
        w = self.weights
        wj = w[:, :, None] * jac  # (2, 3, C, F, N)
        h = np.einsum("pxcfn,pxdfn->cdfn", wj, jac)  # (C, C, F, N)
        g = np.einsum("pxcfn,pxfn->cfn", wj, pts - tgt)  # (C, F, N)
        # Regulariser gradient per global joint, then per local column.
        grad_reg = cfg.rest_weight * (q - self.rest[:, None])
        for prior in priors:
            grad_reg = grad_reg + cfg.smooth_weight * (q - prior)
        # Freeze joints at a bound that the descent direction pushes outward.
        gq = np.zeros_like(q)
        cols = ch.cols
        for c in range(ch.num_cols):
            ok = cols[c] >= 0
            np.add.at(gq, cols[c, ok], g[c, ok])
        gq += grad_reg
        frozen = ((q <= self.lower + 1e-12) & (gq > 0)) | ((q >= self.upper - 1e-12) & (gq < 0))
        keep = (~frozen).astype(float)
        fi = np.arange(F)
        oi, si = self.own_local, self.sh_local
        # Own block (O, O, F, N), coupling (O, S, F, N), shared-shared per finger (S, S, F, N).
        a_oo = h[oi[:, None, :], oi[None, :, :], fi]
        a_os = h[oi[:, None, :], si[None, :, :], fi]
        a_ss = h[si[:, None, :], si[None, :, :], fi]
        g_o, g_s = g[oi, fi], g[si, fi]
        own_keep = keep[self.own_global] * ~self.own_pad[..., None]  # (O, F, N)
        sh_keep = keep[self.shared[self.sh_index]] * ~self.sh_pad[..., None] if self.n_sh else \
            np.zeros((0, F, n))
        # Regularise and damp the own block; padding and frozen joints become identity rows.
        diag = np.einsum("iifn->ifn", a_oo)
        a_oo = a_oo * own_keep[:, None] * own_keep[None, :]
        idx = np.arange(self.n_own)
        a_oo[idx, idx] += (diag * lam + reg) * own_keep + (1.0 - own_keep)
        g_o = (g_o + grad_reg[self.own_global]) * own_keep
        a_os = a_os * own_keep[:, None] * sh_keep[None, :]
        if not self.n_sh:
            x = _chol_solve(a_oo, g_o[:, None])[:, 0]
            step = np.zeros_like(q)
            for i in range(self.n_own):
                ok = ~self.own_pad[i]
                step[self.own_global[i, ok]] = x[i, ok]
            return step
        # Schur complement on the shared joints.
        g_s = g_s * sh_keep
        a_ss = a_ss * sh_keep[:, None] * sh_keep[None, :]
        sol = _chol_solve(a_oo, np.concatenate([g_o[:, None], a_os], axis=1))  # (O, 1+S, F, N)
        x_g, x_s = sol[:, 0], sol[:, 1:]
        red = a_ss - np.einsum("oifn,ojfn->ijfn", a_os, x_s)  # (S, S, F, N)
        red_g = g_s - np.einsum("oifn,ofn->ifn", a_os, x_g)  # (S, F, N)
        ns = len(self.shared)
        big = np.zeros((ns, ns, n))
        rhs = np.zeros((ns, n))
        hdiag = np.zeros((ns, n))
        for f in range(F):
            for i in range(self.n_sh):
                if self.sh_pad[i, f]:
                    continue
                a = self.sh_index[i, f]
                rhs[a] += red_g[i, f]
                hdiag[a] += a_ss[i, i, f]
                for j in range(self.n_sh):
                    if not self.sh_pad[j, f]:
                        big[a, self.sh_index[j, f]] += red[i, j, f]
        sk = keep[self.shared]
        rhs = (rhs + grad_reg[self.shared]) * sk
        big[np.arange(ns), np.arange(ns)] += (hdiag * lam + reg) * sk + (1.0 - sk)
        d_s = _chol_solve(big, rhs[:, None])[:, 0]  # (S, N)
        d_sf = np.where(self.sh_pad[..., None], 0.0, d_s[self.sh_index])  # (S, F, N)
        x = x_g - np.einsum("oifn,ifn->ofn", x_s, d_sf)
        step = np.zeros_like(q)
        for i in range(self.n_own):
            ok = ~self.own_pad[i]
            step[self.own_global[i, ok]] = x[i, ok]
        step[self.shared] = d_s
        return step

    def _tip_error(self, q: np.ndarray, tgt: np.ndarray) -> np.ndarray:
        pts, _ = self.chains.evaluate(q, jacobian=False)
        return np.linalg.norm(pts[1] - tgt[1], axis=0).max(0)  # worst finger, (N,)

    def _restart(self, q: np.ndarray, tgt: np.ndarray, valid: np.ndarray, temporal: bool) -> np.ndarray:
        """Re-solve frames with a large fingertip error from other seeds, keeping the best."""
        cfg = self.config
        bad = np.flatnonzero((self._tip_error(q, tgt) > cfg.restart_error_m) & valid)
        if not len(bad):
            return q
        n = q.shape[1]
        seeds = []
        if temporal and n > 1:
            seeds += [q[:, np.maximum(bad - 1, 0)], q[:, np.minimum(bad + 1, n - 1)]]
        for frac in (0.6, 1.0):  # fixed seeds further toward, and at, the middle of every range
            seed = self.hand.clip(self.rest + frac * (self.middle - self.rest))
            seeds.append(np.repeat(seed[:, None], len(bad), axis=1))
        sub = tgt[..., bad]
        best_q = q[:, bad]
        none = np.zeros((0,) + best_q.shape)
        pts, _ = self.chains.evaluate(best_q, jacobian=False)
        best = self._cost(pts, sub, best_q, none)
        for seed in seeds:
            cand = self._lm(np.ascontiguousarray(seed), sub, none, cfg.restart_iterations)
            pts, _ = self.chains.evaluate(cand, jacobian=False)
            cost = self._cost(pts, sub, cand, none)
            better = cost < best
            best_q = np.where(better, cand, best_q)
            best = np.where(better, cost, best)
        q = q.copy()
        q[:, bad] = best_q
        return q

    @staticmethod
    def _neighbour_mean(q: np.ndarray, valid: np.ndarray) -> np.ndarray:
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


def retarget_episode(keypoints: np.ndarray, hand: str, side: str,
                     config: RetargetConfig | None = None) -> tuple[RetargetResult, dict]:
    """Convenience for the pipeline: one episode's glove keypoints (N, 25, 3) -> (result, summary)."""
    result = Retargeter(HandModel.load(hand, side), config).retarget(keypoints)
    return result, fingertip_error_summary(result)
