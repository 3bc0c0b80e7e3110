"""Children that end with their parent (kernel parent-death signal, and the lifeline pipe where that is not
available), and the stop signals of a run (SIGTERM / SIGHUP as Ctrl-C, deferred while outputs are written)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _processes import process_alive, wait_until_gone

from odometry.base import processes
from odometry.base.processes import StopRequested, deferring_stops, stop_on_signals, stopped_by

ROOT = Path(__file__).resolve().parents[3]
posix_only = pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="POSIX signals")


@pytest.fixture
def ctrl_c_raises():
    """Ctrl-C as a terminal session has it: a process started in the background without job control inherits an
    ignored SIGINT, which Python and `deferring_stops` leave ignored."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


# A parent that starts two tied children (one of which starts a tied grandchild), prints their pids, then
# waits to be killed. ``sys.argv[1]`` == "pipe" leaves the kernel's parent-death signal out.
FAMILY = """
import multiprocessing, os, sys, time
from odometry.base import processes

def grandchild(line):
    processes.tie_to_parent(line)
    time.sleep(600)

def child(line, pids):
    processes.tie_to_parent(line)
    context = multiprocessing.get_context("fork")
    nested = context.Process(target=grandchild, args=(processes.lifeline(context),))
    nested.start()
    pids.put(nested.pid)
    time.sleep(600)

if __name__ == "__main__":
    processes.USE_PRCTL = sys.argv[1] != "pipe"
    context = multiprocessing.get_context(sys.argv[2])
    pids = context.Queue()
    kids = [context.Process(target=child, args=(processes.lifeline(context), pids)) for _ in range(2)]
    for kid in kids:
        kid.start()
    family = [kid.pid for kid in kids] + [pids.get(timeout=60) for _ in kids]
    print(" ".join(map(str, family)), flush=True)
    time.sleep(600)
"""


@posix_only
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc")
@pytest.mark.parametrize(
    ("tie", "start"), [("prctl", "fork"), ("pipe", "fork"), ("pipe", "spawn")], ids=["kernel", "pipe", "pipe-spawn"]
)
def test_children_and_grandchildren_end_when_the_parent_is_killed(tmp_path, tie, start):
    script = tmp_path / "family.py"
    script.write_text(FAMILY)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    parent = subprocess.Popen([sys.executable, str(script), tie, start], stdout=subprocess.PIPE, text=True, env=env)
    try:
        family = [int(pid) for pid in parent.stdout.readline().split()]
        assert len(family) == 4 and all(process_alive(pid) for pid in family)
        parent.kill()  # SIGKILL: no handler, no cleanup in the parent
        parent.wait(timeout=30)
        assert wait_until_gone(family) == []
    finally:
        parent.kill()
        parent.wait()


def test_a_child_whose_parent_died_before_the_tie_ends_at_once():
    line = processes.lifeline()
    line.parent_pid = -1  # as if the parent had gone before the child got to tie itself
    pid = os.fork()
    if pid == 0:  # the child
        try:
            processes.tie_to_parent(line)
        finally:
            os._exit(0)  # reached only if the tie did not end the child
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == processes.ORPHAN_EXIT_CODE


@posix_only
def test_sigterm_raises_stop_requested_inside_the_block_only():
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(StopRequested) as info:
        with stop_on_signals():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler runs at the next bytecode: the sleep is cut short
    assert info.value.signal_name == "SIGTERM" and stopped_by(info.value) == "SIGTERM"
    assert isinstance(info.value, KeyboardInterrupt)  # so a stopped run is handled like Ctrl-C
    assert signal.getsignal(signal.SIGTERM) == before
    assert stopped_by(KeyboardInterrupt()) == "SIGINT" and stopped_by(ValueError("x")) == "error"


@posix_only
def test_an_application_handler_is_left_alone():
    seen = []
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: seen.append(signum))
    try:
        with stop_on_signals():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.01)
        assert seen == [signal.SIGTERM]
    finally:
        signal.signal(signal.SIGTERM, previous)


@posix_only
def test_a_stop_during_writing_waits_for_the_block_to_end(ctrl_c_raises):
    done = []
    with pytest.raises(StopRequested):
        with stop_on_signals():
            with deferring_stops():
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(0.01)
                done.append("written")  # the block goes on after the signal
    assert done == ["written"]
    with pytest.raises(KeyboardInterrupt):
        with deferring_stops():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)
            done.append("again")
    assert done == ["written", "again"]


@posix_only
def test_a_second_ctrl_c_cuts_the_writing_short(ctrl_c_raises):
    done = []
    with pytest.raises(KeyboardInterrupt):
        with deferring_stops():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)
            done.append("not reached")
    assert done == []
    assert signal.getsignal(signal.SIGINT) == signal.default_int_handler


# A pool whose workers are tied to this process, ended by ``with`` (``Pool.terminate``) while one worker is idle.
POOL = """
import multiprocessing, time
from odometry.base import processes

def job(x):
    time.sleep(0.05 * x)
    return x

if __name__ == "__main__":
    context = multiprocessing.get_context("spawn")
    for attempt in range(3):
        with context.Pool(2, processes.tie_to_parent, (processes.lifeline(context), True)) as pool:
            print(sum(pool.imap_unordered(job, [3, 1, 2])), flush=True)
"""


@posix_only
def test_a_pool_of_tied_workers_ends_when_the_pool_is_terminated(tmp_path):
    # Pool.terminate holds the task queue's lock until SIGTERM has ended every worker: a tied pool worker that
    # ignored SIGTERM, as the odometry process does, hung its parent here on the first attempt.
    script = tmp_path / "pool.py"
    script.write_text(POOL)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["6", "6", "6"]


# numpy's BLAS threads in the parent, and in a tied pool worker after its first product.
BLAS_THREADS = """
import json, multiprocessing
import numpy as np
from threadpoolctl import threadpool_info
from odometry.base import processes

def blas_threads(_=None):
    np.ones((200_000, 3)) @ np.eye(3)  # rows enough for OpenBLAS to fan out
    return sorted({pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"})

if __name__ == "__main__":
    before = blas_threads()
    context = multiprocessing.get_context("spawn")
    with context.Pool(1, processes.tie_to_parent, (processes.lifeline(context), True)) as pool:
        print(json.dumps({"child": pool.apply(blas_threads), "before": before, "after": blas_threads()}))
"""


def test_tied_children_run_numpy_blas_on_one_thread_and_the_parent_keeps_its_own(tmp_path):
    # Two OpenBLAS threads in each training loader doubled its CPU time for the same wall time and bits.
    script = tmp_path / "blas.py"
    script.write_text(BLAS_THREADS)
    env = {key: value for key, value in os.environ.items() if not key.endswith("_NUM_THREADS")}
    env["PYTHONPATH"] = str(ROOT)
    done = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    threads = json.loads(done.stdout)
    if threads["before"] == [1]:
        pytest.skip("numpy's BLAS runs one thread here anyway: nothing to tell the cap from")
    assert threads["child"] == [1]
    assert threads["after"] == threads["before"], "the child's cap reached the parent"


_RSS_KEPT_AFTER_FREE = """
import sys, numpy as np
from odometry.base.processes import keep_freed_memory
if sys.argv[1] == "keep":
    assert keep_freed_memory() and keep_freed_memory()
def resident():
    return int(open("/proc/self/statm").read().split()[1]) * 4096
before = resident()
block = np.ones(20 << 17)  # 20 MiB
del block
print((resident() - before) >> 20)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt and /proc are Linux's")
def test_freed_scan_sized_arrays_stay_with_the_process():
    """A freed 20 MiB array goes back to the system by default; after keep_freed_memory its pages stay for the
    next scan's arrays."""
    kept = []
    for mode in ("default", "keep"):
        run = subprocess.run([sys.executable, "-c", _RSS_KEPT_AFTER_FREE, mode], capture_output=True, text=True)
        assert run.returncode == 0, run.stderr
        kept.append(int(run.stdout))
    assert kept[0] < 5 and kept[1] >= 19
