"""Wall time per pipeline stage, and the stage names every report of a run uses.

Stages: ``read`` and ``odometry`` (in the odometry process, merged back), ``odometry_wait`` (the loop closer
waiting for it), ``loop_closure`` per keyframe, which holds ``descriptor``, ``icp_preparation``,
``gravity`` (the up of `loopclosure.gravity`), ``verification`` and ``pose_graph`` (timed inside it; the rest
of it is ``retrieval``),
``final_optimisation`` and ``outputs``.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager

#: The stages a summary table shows, in pipeline order.
STAGES = (
    "read",
    "odometry",
    "descriptor",
    "icp_preparation",
    "gravity",
    "retrieval",
    "verification",
    "pose_graph",
    "final_optimisation",
    "outputs",
)
#: The stages timed inside ``loop_closure``.
LOOP_CLOSURE_PARTS = ("descriptor", "icp_preparation", "gravity", "verification", "pose_graph")
#: The top-level stages that process frames (the others lie inside them or produce no pose).
FRAME_STAGES = ("odometry", "loop_closure", "final_optimisation")


class StageTimer:
    """Wall time and call count per pipeline stage."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)

    def state(self) -> tuple[dict[str, float], dict[str, int]]:
        return dict(self.seconds), dict(self.calls)

    def merge(self, state: tuple[dict[str, float], dict[str, int]]) -> None:
        """Add the stages timed by another timer (another process's)."""
        seconds, calls = state
        for stage, value in seconds.items():
            self.seconds[stage] += value
            self.calls[stage] += calls[stage]

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] += time.perf_counter() - start
            self.calls[stage] += 1

    def wrap(self, owner: object, method: str, stage: str) -> None:
        """Time every call of ``owner.method`` (an instance attribute shadows the bound method)."""
        inner = getattr(owner, method)

        def timed(*args, **kwargs):
            with self(stage):
                return inner(*args, **kwargs)

        setattr(owner, method, timed)

    def report(self) -> dict[str, dict[str, float]]:
        """stage -> total_s, calls, ms_per_call, hz (calls per second of that stage's own time), with
        ``retrieval``: the part of ``loop_closure`` outside its timed parts."""
        out = {stage: _figures(seconds, self.calls[stage]) for stage, seconds in self.seconds.items()}
        if "loop_closure" in out:
            nested = sum(out.get(s, {}).get("total_s", 0.0) for s in LOOP_CLOSURE_PARTS)
            retrieval = max(0.0, out["loop_closure"]["total_s"] - nested)
            out["retrieval"] = _figures(retrieval, out["loop_closure"]["calls"])
        return out


def _figures(seconds: float, calls: int) -> dict[str, float]:
    return {
        "total_s": seconds,
        "calls": calls,
        "ms_per_call": 1000.0 * seconds / calls if calls else float("nan"),
        "hz": calls / seconds if seconds > 0 else float("nan"),
    }


class TimedDescriptor:
    """A descriptor whose ``describe`` calls are timed; everything else is the wrapped descriptor's."""

    def __init__(self, inner, timer: StageTimer, stage: str = "descriptor"):
        self._inner, self._timer, self._stage = inner, timer, stage

    def describe(self, *args, **kwargs):
        with self._timer(self._stage):
            return self._inner.describe(*args, **kwargs)

    def __getattr__(self, name: str):
        return getattr(self._inner, name)
