"""What every baseline runner returns, and the subprocess call they share."""

from __future__ import annotations

import re
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from odometry.base.errors import LoopClosureError

#: Lines of a failing tool's output kept in the skip reason.
TAIL_LINES = 15


class BaselineUnavailable(LoopClosureError, RuntimeError):
    """A baseline cannot run here (no virtual environment, missing system library, the tool failed)."""


@dataclass
class BaselineResult:
    """Poses (KITTI camera frame, like the tools write them), closures (pairs of ids), or why it was skipped.

    Attributes:
        closures: (K, 2) ids of the closed pairs: frames, or local maps where the tool only reports those
            (``closure_unit`` says which).
        seconds: wall time of the whole command (start-up, frame loop, writing its outputs).
        loop_seconds: time of its frame loop alone, from its progress bar, or None when that was not printed.
    """

    name: str
    poses: np.ndarray | None = None
    closures: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    closure_unit: str = "frame"
    seconds: float = 0.0
    loop_seconds: float | None = None
    output_dir: Path | None = None
    skipped: str | None = None

    @property
    def ok(self) -> bool:
        return self.skipped is None and self.poses is not None

    @property
    def fps(self) -> float | None:
        """Frames per second of the frame loop (of the whole command when the loop time is unknown)."""
        if self.poses is None:
            return None
        seconds = self.loop_seconds or self.seconds
        return len(self.poses) / seconds if seconds > 0 else None


@dataclass
class ToolRun:
    """A finished command: its wall time and everything it printed (stdout then stderr)."""

    seconds: float
    output: str


def run_tool(command: list[str], cwd: Path, timeout_s: float) -> ToolRun:
    """Run ``command`` in ``cwd``; raises `BaselineUnavailable` with its output's tail when it fails."""
    start = time.perf_counter()
    try:
        done = subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=timeout_s, check=False)
    except FileNotFoundError as err:
        raise BaselineUnavailable(f"{command[0]} is not installed: {err}") from None
    except subprocess.TimeoutExpired:
        raise BaselineUnavailable(f"{Path(command[0]).name} ran past {timeout_s:.0f} s") from None
    if done.returncode != 0:
        tail = "\n".join((done.stdout + done.stderr).strip().splitlines()[-TAIL_LINES:])
        raise BaselineUnavailable(f"{Path(command[0]).name} exited with {done.returncode}:\n{tail}")
    return ToolRun(time.perf_counter() - start, done.stdout + done.stderr)


#: A finished tqdm bar: ``300/300 [05:22<00:00, ...`` (elapsed as [H:]MM:SS).
_TQDM_DONE = re.compile(r"(\d+)/(\1) \[(?:(\d+):)?(\d+):(\d\d)<")


def progress_seconds(output: str) -> float | None:
    """Elapsed time of the last finished tqdm progress bar in ``output`` (whole seconds), None if there is none."""
    done = _TQDM_DONE.findall(output)
    if not done:
        return None
    _, _, hours, minutes, seconds = done[-1]
    return 3600.0 * int(hours or 0) + 60.0 * int(minutes) + int(seconds)


def newest(root: Path, pattern: str, exclude: str | None = None) -> Path:
    """The most recently written file under ``root`` matching ``pattern`` (tools write timestamped folders)."""
    found = [p for p in root.rglob(pattern) if p.is_file() and (exclude is None or exclude not in p.name)]
    if not found:
        raise BaselineUnavailable(f"the tool wrote no {pattern} under {root}")
    return max(found, key=lambda p: p.stat().st_mtime)
