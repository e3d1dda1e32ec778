"""The co-training sampler: every batch holds exactly round(B * w_r / (w_r + w_h)) robot samples.

w_r and w_h are the summed weights of the robot and of the human datasets; w_r = 0 (human only) and
w_h = 0 (robot only) are the limits. Inside each share, several datasets are mixed by weight: each
gets the floor or the ceiling of its quota in every batch, the ceilings going to the datasets
furthest behind their cumulative target (largest remainder, with the remainder carried from batch
to batch), so the counts are exact in every batch and the shares converge to the weights over
batches. Samples are drawn with replacement, uniformly over a dataset's valid sample starts, from
an endless stream with no epochs: batch b is a pure function of (seed, rank, b), so a resumed run
continues the same sequence from `state_dict()`, whatever was prefetched before it stopped.
Each drawn sample also carries its own augmentation seed, so workers augment reproducibly.
"""
from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from fractions import Fraction
from typing import Any

import numpy as np

from trainer.data.replay import DataError

ROBOT, HUMAN = "robot", "human"
Key = tuple[int, int, int]  # (dataset index, step index, augmentation seed)
CARRY_EVERY = 256  # batches between the remainders kept, so any batch's counts are cheap to recompute


def robot_count(batch_size: int, robot_weight: float, human_weight: float) -> int:
    """round(B * w_r / (w_r + w_h)) in exact arithmetic, Python's round (a half goes to the even count)."""
    if not (robot_weight >= 0 and human_weight >= 0 and robot_weight + human_weight > 0):  # NaN too
        raise DataError(f"co-training weights must be >= 0 and not both 0 (robot {robot_weight}, human {human_weight})")
    r, h = _exact(robot_weight), _exact(human_weight)
    return round(batch_size * r / (r + h))  # round() of a Fraction is an int


def _exact(w: float) -> Fraction:
    """A weight as the fraction it was written as (0.3 -> 3/10, not the nearest binary double)."""
    return Fraction(float(w)).limit_denominator(10**9)


class CoTrainingSampler:
    """Endless batches of keys (dataset index, step index, augmentation seed).

    `starts[i]` are dataset i's valid sample starts (step indices), `embodiments[i]` its embodiment,
    `weights[i]` its weight (0: never drawn). With DDP each rank builds its own sampler with its
    `rank` (a different stream) and its per-rank `batch_size`; the ratio is then exact on every rank.
    """

    def __init__(self, starts: Sequence[np.ndarray], embodiments: Sequence[str], weights: Sequence[float],
                 batch_size: int, seed: int = 0, rank: int = 0) -> None:
        if not len(starts) == len(embodiments) == len(weights):
            raise DataError("sampler: starts, embodiments and weights need one entry per dataset")
        if batch_size < 1:
            raise DataError(f"batch_size must be >= 1, got {batch_size}")
        bad = [e for e in embodiments if e not in (ROBOT, HUMAN)]
        if bad:
            raise DataError(f"sampler: embodiment {bad[0]!r} is neither {ROBOT!r} nor {HUMAN!r}")
        self.starts = [np.asarray(s, np.int64) for s in starts]
        self.embodiments = list(embodiments)
        self.weights = np.asarray(weights, np.float64)
        if np.any(self.weights < 0) or not np.all(np.isfinite(self.weights)):
            raise DataError(f"dataset weights must be finite and >= 0, got {self.weights.tolist()}")
        empty = [i for i, s in enumerate(self.starts) if self.weights[i] > 0 and not len(s)]
        if empty:
            raise DataError(f"dataset {empty[0]} has weight {self.weights[empty[0]]:g} but no valid samples")
        self.batch_size, self.seed, self.rank = int(batch_size), int(seed), int(rank)
        self.groups = {e: np.array([i for i, x in enumerate(self.embodiments) if x == e and self.weights[i] > 0], int)
                       for e in (ROBOT, HUMAN)}
        w = {e: float(sum(_exact(self.weights[i]) for i in g)) for e, g in self.groups.items()}
        self.n_robot = robot_count(self.batch_size, w[ROBOT], w[HUMAN])
        self.share = {ROBOT: self.n_robot, HUMAN: self.batch_size - self.n_robot}
        # Exact arithmetic, so that the counts of batch 70000 are the same on every machine.
        self._quota: dict[str, list[Fraction]] = {}
        for e, g in self.groups.items():
            fw = [_exact(self.weights[i]) for i in g]
            self._quota[e] = [self.share[e] * f / sum(fw) for f in fw] if fw else []
        self._carries: dict[int, dict[str, tuple[Fraction, ...]]] = {0: self._zero_carry()}
        self._last = (0, self._carries[0])
        self.position = 0  # the next batch a fresh iteration yields

    # -- counts ------------------------------------------------------------------------------------
    def counts(self, batch: int) -> np.ndarray:
        """Samples per dataset in batch `batch` (deterministic; independent of the seed)."""
        out = np.zeros(len(self.starts), np.int64)
        carry = self._carry(batch)
        for e, g in self.groups.items():
            if len(g):
                out[g] = self._step(e, carry[e])[0]
        return out

    def _step(self, group: str, carry: tuple[Fraction, ...]) -> tuple[list[int], tuple[Fraction, ...]]:
        """One batch of a share: every dataset its quota's floor, the ceilings to the datasets with the
        largest carried remainder (ties by index); returns the counts and the next carry."""
        q = self._quota[group]
        if not q:
            return [], carry
        target = [qi + ci for qi, ci in zip(q, carry)]
        counts = [math.floor(qi) for qi in q]
        extra = self.share[group] - sum(counts)
        order = sorted(range(len(q)), key=lambda i: (-(target[i] - counts[i]), i))
        for i in order[:extra]:
            counts[i] += 1
        return counts, tuple(t - c for t, c in zip(target, counts))

    def _carry(self, batch: int) -> dict[str, tuple[Fraction, ...]]:
        """The remainders carried into `batch`, stepped forward from the nearest earlier known batch
        (kept every CARRY_EVERY batches and for the last one asked, so a stream costs O(1) a batch)."""
        if batch < 0:
            raise DataError(f"batch index must be >= 0, got {batch}")
        known = max(k for k in self._carries if k <= batch)
        if self._last[0] <= batch and self._last[0] > known:
            known, carry = self._last
        else:
            carry = self._carries[known]
        for b in range(known, batch):
            carry = {e: self._step(e, c)[1] for e, c in carry.items()}
            if (b + 1) % CARRY_EVERY == 0:
                self._carries[b + 1] = carry
        self._last = (batch, carry)
        return carry

    def _zero_carry(self) -> dict[str, tuple[Fraction, ...]]:
        return {e: tuple(Fraction(0) for _ in g) for e, g in self.groups.items()}

    # -- batches -----------------------------------------------------------------------------------
    def batch(self, b: int) -> list[Key]:
        """Batch b: its keys, in an order shuffled across datasets."""
        rng = np.random.default_rng([self.seed, self.rank, b])
        keys: list[tuple[int, int]] = []
        for i, c in enumerate(self.counts(b)):
            if c:
                keys += [(i, int(s)) for s in self.starts[i][rng.integers(0, len(self.starts[i]), int(c))]]
        seeds = rng.integers(0, 2**63 - 1, len(keys))
        order = rng.permutation(len(keys))
        return [(keys[j][0], keys[j][1], int(seeds[j])) for j in order]

    def __iter__(self) -> Iterator[list[Key]]:
        while True:
            b = self.position
            self.position += 1
            yield self.batch(b)

    # -- resume ------------------------------------------------------------------------------------
    def state_dict(self, position: int | None = None) -> dict[str, Any]:
        """Where the stream stands: the next batch (`position`, by default the sampler's own; the
        loader passes the batches it handed out, since workers prefetch ahead) and the remainders
        carried into it (exact fractions as strings), so a resume need not replay the stream."""
        position = self.position if position is None else int(position)
        carry = self._carry(position)
        return {"position": position, "seed": self.seed, "rank": self.rank, "batch_size": self.batch_size,
                "counts": self.counts(0).tolist(), "carry": {e: [str(f) for f in c] for e, c in carry.items()}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        try:
            position, seed, size = int(state["position"]), int(state["seed"]), int(state["batch_size"])
            counts = [int(c) for c in state["counts"]]
            carry = {e: tuple(Fraction(f) for f in state["carry"][e]) for e in self.groups}
        except (KeyError, TypeError, ValueError, ZeroDivisionError):
            raise DataError("sampler state malformed (need position, seed, batch_size, counts, carry)") from None
        if size != self.batch_size or counts != self.counts(0).tolist() or \
                any(len(carry[e]) != len(g) for e, g in self.groups.items()):
            raise DataError(f"the saved sampler drew batches of {size} as {counts} per dataset; this config gives "
                            f"{self.batch_size} as {self.counts(0).tolist()} (resume with the same datasets, "
                            f"weights and batch size)")
        self.position, self.seed = position, seed
        self._carries[position] = carry
        self._last = (position, carry)
