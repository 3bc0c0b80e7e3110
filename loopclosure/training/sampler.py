"""Batches of positive pairs (spec C.3, the sampler of MinkLoc3Dv2 / MinkUNeXt-SI), seeded per epoch.

Each epoch every element is drawn once from a shuffled pool; it is paired with a random positive that is
still unused (or any positive if all are used) and both leave the pool. Batches are flushed at
``batch_size``; the last partial batch is kept when it has at least two pairs. Elements without any
positive are skipped. The batches of an epoch depend only on (seed, epoch), which is what makes a resumed
run draw the same batches as an uninterrupted one.

With ``worlds`` and ``worlds_per_batch``, each batch draws its pairs from a few worlds only (chosen with
probability proportional to what is left of them, so they drain together). Over many worlds a batch drawn from
all of them pits each query against other worlds' scans, told apart by their style; retrieval ranks a query
against its own world's places, and grouped batches make those the negatives the loss sees (on the simulated
campuses two worlds per batch were no better than all: model card, v9).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from loopclosure.training.tuples import TrainingTuples
from odometry.base.errors import ConfigError


class _IndexPool:
    """A set with O(1) random choice and removal (swap with the last element)."""

    def __init__(self, items: np.ndarray) -> None:
        self.items = [int(i) for i in items]
        self.where = {item: pos for pos, item in enumerate(self.items)}

    def __len__(self) -> int:
        return len(self.items)

    def __contains__(self, item: int) -> bool:
        return item in self.where

    def choose(self, rng: np.random.Generator) -> int:
        return self.items[int(rng.integers(len(self.items)))]

    def remove(self, item: int) -> None:
        pos = self.where.pop(item)
        last = self.items.pop()
        if pos < len(self.items):
            self.items[pos] = last
            self.where[last] = pos


class PositivePairBatchSampler:
    """Iterates over one epoch's batches (lists of element indices into the tuples).

    Args:
        tuples: positives of every element.
        batch_size: elements per batch (the paper's 2048: 1024 pairs); must be even.
        seed: base seed; epoch e uses ``numpy.random.default_rng([seed, e])``.
        multiple_of: every batch length is trimmed to a multiple of this (even) number, so that a global batch
            splits evenly over DDP ranks and chunks; pairs stay whole.
        worlds: (M,) world index of every element (positives never cross worlds); None: one world.
        worlds_per_batch: pairs of a batch come from this many worlds, in equal shares (0: from all of them).
    """

    def __init__(
        self,
        tuples: TrainingTuples,
        batch_size: int,
        seed: int = 42,
        multiple_of: int = 2,
        worlds: np.ndarray | None = None,
        worlds_per_batch: int = 0,
    ) -> None:
        if batch_size < 4 or batch_size % 2:
            raise ConfigError(f"batch_size must be even and >= 4, got {batch_size}")
        if multiple_of < 2 or multiple_of % 2 or batch_size % multiple_of:
            raise ConfigError(f"multiple_of={multiple_of} must be even and divide batch_size={batch_size}")
        pairs = batch_size // 2
        if not 0 <= worlds_per_batch <= pairs:
            raise ConfigError(f"worlds_per_batch must be 0..{pairs} (the pairs of a batch), got {worlds_per_batch}")
        if worlds is not None and np.shape(worlds) != (len(tuples),):
            raise ConfigError(f"worlds has shape {np.shape(worlds)}, expected ({len(tuples)},): one per element")
        grouped = worlds is not None and worlds_per_batch > 0
        self.worlds = np.asarray(worlds, dtype=np.int64) if grouped else np.zeros(len(tuples), dtype=np.int64)
        self.tuples = tuples
        self.batch_size = batch_size
        self.seed = seed
        self.multiple_of = multiple_of
        self.worlds_per_batch = worlds_per_batch
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def state_dict(self) -> dict:
        return {"seed": self.seed, "epoch": self.epoch, "batch_size": self.batch_size}

    def load_state_dict(self, state: dict) -> None:
        self.seed, self.epoch, self.batch_size = int(state["seed"]), int(state["epoch"]), int(state["batch_size"])

    def batches(self) -> list[list[int]]:
        rng = np.random.default_rng([self.seed, self.epoch])
        order = rng.permutation(len(self.tuples))
        pools = [_IndexPool(order[self.worlds[order] == w]) for w in np.unique(self.worlds)]
        batches: list[list[int]] = []
        while True:
            active = [pool for pool in pools if len(pool)]
            if not active:
                return batches
            current: list[int] = []
            chosen = self._choose_worlds(active, rng)
            shares = np.full(len(chosen), self.batch_size // 2 // len(chosen))
            shares[: self.batch_size // 2 % len(chosen)] += 1
            for pool, pairs in zip(chosen, shares, strict=True):
                current += self._draw_pairs(pool, int(pairs), rng)
            self._flush(current, batches)

    def _choose_worlds(self, active: list[_IndexPool], rng: np.random.Generator) -> list[_IndexPool]:
        count = self.worlds_per_batch or len(active)
        if len(active) <= count:
            return active
        sizes = np.array([len(pool) for pool in active], dtype=np.float64)
        picks = rng.choice(len(active), size=count, replace=False, p=sizes / sizes.sum())
        return [active[int(i)] for i in picks]

    def _draw_pairs(self, pool: _IndexPool, pairs: int, rng: np.random.Generator) -> list[int]:
        """Up to ``pairs`` (anchor, positive) pairs from one world's pool, both leaving it."""
        drawn: list[int] = []
        while len(drawn) < 2 * pairs and len(pool):
            anchor = pool.choose(rng)
            pool.remove(anchor)
            positives = self.tuples.positives[anchor]
            if len(positives) == 0:
                continue
            unused = [int(p) for p in positives if int(p) in pool]
            if unused:
                partner = unused[int(rng.integers(len(unused)))]
                pool.remove(partner)
            else:
                partner = int(positives[int(rng.integers(len(positives)))])
            drawn += [anchor, partner]
        return drawn

    def _flush(self, current: list[int], batches: list[list[int]]) -> None:
        keep = len(current) - len(current) % self.multiple_of
        if keep >= 4:
            batches.append(current[:keep])

    def __iter__(self) -> Iterator[list[int]]:
        return iter(self.batches())

    def __len__(self) -> int:
        return len(self.batches())
