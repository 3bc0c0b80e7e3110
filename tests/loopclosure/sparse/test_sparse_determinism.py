"""Bit identity run to run and across thread counts; CPU vs CUDA when a GPU is present."""

import os
import subprocess
import sys
import time

import pytest
import torch
from _sparse_helpers import random_sites

from loopclosure import sparse as ME
from loopclosure.sparse.deterministic import mm, outer_sum, row_sum, segment_sums


class _Net(torch.nn.Module):
    """Every kind of layer once: stem k5, BN, strided k2, submanifold k3, LN, GELU, 1x1, transposed k2, cat."""

    def __init__(self):
        super().__init__()
        self.stem = ME.MinkowskiConvolution(1, 8, kernel_size=5)
        self.bn = ME.MinkowskiBatchNorm(8)
        self.down = ME.MinkowskiConvolution(8, 16, kernel_size=2, stride=2)
        self.block = ME.MinkowskiConvolution(16, 64, kernel_size=3)
        self.norm = ME.MinkowskiLayerNorm(64)
        self.point = ME.MinkowskiConvolution(64, 16, kernel_size=1, bias=True)
        self.up = ME.MinkowskiConvolutionTranspose(16, 8, kernel_size=2, stride=2)
        self.final = ME.MinkowskiConvolution(16, 32, kernel_size=1, bias=True)
        self.relu, self.gelu = ME.MinkowskiReLU(), ME.MinkowskiGELU()

    def forward(self, x):
        stem = self.relu(self.bn(self.stem(x)))
        y = self.point(self.gelu(self.norm(self.block(self.down(stem)))))
        y = self.final(ME.cat(self.up(y), stem))
        return ME.global_pool(y, "gem")


def _run(threads: int, device: str = "cpu"):
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        torch.manual_seed(0)
        net = _Net().to(device)
        coordinates = random_sites(14, 2, 0.15, seed=1).to(device)
        features = torch.rand(len(coordinates), 1, generator=torch.Generator().manual_seed(2)).to(device)
        features.requires_grad_()
        out = net(ME.SparseTensor(features, coordinates))
        out.square().sum().backward()
        return [out.detach(), features.grad] + [p.grad for p in net.parameters()] + [net.bn.bn.running_var]
    finally:
        torch.set_num_threads(previous)


def test_network_bit_identical_across_runs_and_thread_counts(engine_workers_uncapped):
    one = _run(1)
    again = _run(1)
    two = _run(2)
    assert all(t is not None for t in one)
    for a, b, c in zip(one, again, two, strict=True):
        assert torch.equal(a, b)
        assert torch.equal(a, c)


@pytest.mark.parametrize(
    ("rows", "c_in", "c_out"),
    [
        (5000, 1, 32),
        (303, 1, 8),
        (300, 1, 512),
        (3000, 1024, 256),
        (2000, 320, 192),
        (900, 2048, 8),
        (6000, 2, 200),
        (142, 1024, 256),  # MKL split this 1024-wide reduction between 2 threads
        (1, 512, 256),  # and single rows (matrix-vector) from 256 channels on
        (5, 16, 64),  # an AMD EPYC's MKL computed 5-7 row products differently with 2 threads
        (7, 64, 16),
        (40000, 64, 256),  # several row blocks, shared between the workers
    ],
)
def test_products_and_row_sums_do_not_depend_on_threads(rows, c_in, c_out, engine_workers_uncapped):
    g = torch.Generator().manual_seed(rows)
    a, b = torch.randn(rows, c_in, generator=g), torch.randn(rows, c_out, generator=g)
    w = torch.randn(c_in, c_out, generator=g)
    results = []
    for threads in (1, 2, 3):
        previous = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            results.append((mm(a, w), outer_sum(a, b), row_sum(b)))
        finally:
            torch.set_num_threads(previous)
    for other in results[1:]:
        for x, y in zip(results[0], other, strict=True):
            assert torch.equal(x, y)
    assert torch.allclose(results[0][1].double(), a.t().double() @ b.double(), rtol=1e-4, atol=1e-3)


def test_segment_sums_add_each_segments_rows_in_order():
    g = torch.Generator().manual_seed(3)
    x = torch.randn(7000, 96, generator=g)
    lengths = torch.tensor([2500, 0, 4499, 1])
    sums = segment_sums(x, lengths)
    # The same bits as torch's serial segment_reduce, and a float64 sum within float32 rounding.
    assert torch.equal(sums, torch.segment_reduce(x, "sum", lengths=lengths, initial=0.0))
    bounds = [0, *torch.cumsum(lengths, 0).tolist()]
    exact = torch.stack([x[a:b].double().sum(0) for a, b in zip(bounds[:-1], bounds[1:], strict=True)])
    assert torch.allclose(sums.double(), exact, atol=1e-3) and not sums[1].any()
    source = x[:50].clone().requires_grad_()
    segment_sums(source, torch.tensor([20, 30])).square().sum().backward()
    expected = 2 * torch.cat([source[:20].sum(0).expand(20, -1), source[20:].sum(0).expand(30, -1)])
    assert torch.allclose(source.grad, expected.detach(), atol=1e-5)


@pytest.mark.parametrize("rows", [1, 37, 4099])
def test_row_wise_modules_give_one_calls_bits_with_their_rows_shared_out(rows, monkeypatch, engine_workers_uncapped):
    monkeypatch.setattr(ME.parallel, "MAP_BLOCK_ELEMENTS", 64 * 64)  # 64-row blocks: many of them
    g = torch.Generator().manual_seed(rows)
    x = ME.SparseTensor(torch.randn(rows, 64, generator=g), random_sites(20, 1, 1.0, seed=rows)[:rows])
    norm, gelu, bn = ME.MinkowskiLayerNorm(64), ME.MinkowskiGELU(), ME.MinkowskiBatchNorm(64).eval()
    with torch.no_grad():
        norm.weight.normal_(generator=g), norm.bias.normal_(generator=g), bn.bn.running_var.uniform_(0.5, 2.0)
    reference = [
        torch.nn.functional.layer_norm(x.F, (64,), norm.weight, norm.bias, eps=norm.eps),
        torch.nn.functional.gelu(x.F),
        bn.bn(x.F),
    ]
    previous = torch.get_num_threads()
    for threads in (1, 2, 3):
        torch.set_num_threads(threads)
        try:
            with torch.inference_mode(), ME.engine_threads():
                results = [norm(x).F, gelu(x).F, bn(x).F]
        finally:
            torch.set_num_threads(previous)
        for got, want in zip(results, reference, strict=True):
            assert torch.allclose(got, want, atol=1e-5)
        if threads == 1:
            first = results
        assert all(torch.equal(a, b) for a, b in zip(results, first, strict=True))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_cuda_matches_cpu_and_is_bit_identical_run_to_run():
    cpu = _run(1)
    gpu = _run(1, "cuda")
    gpu_again = _run(1, "cuda")
    for a, b, c in zip(cpu, gpu, gpu_again, strict=True):
        assert torch.equal(b, c)
        assert torch.allclose(a, b.cpu(), rtol=1e-4, atol=1e-5)


def test_engine_scope_restores_the_callers_threads_and_uses_them_as_workers(engine_workers_uncapped):
    previous = torch.get_num_threads()
    torch.set_num_threads(3)
    try:
        assert ME.parallel.workers() == 3
        with ME.engine_threads():
            assert torch.get_num_threads() == 1 and ME.parallel.workers() == 3
            with ME.engine_threads():
                assert torch.get_num_threads() == 1
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 3
        with pytest.raises(RuntimeError), ME.engine_threads():
            raise RuntimeError("a failing forward")
        assert torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(previous)


def test_engine_workers_are_capped_at_the_cpus_other_processes_leave_free(monkeypatch):
    monkeypatch.setattr(ME.parallel._cpu_share, "free_cpus", lambda: 1)
    previous = torch.get_num_threads()
    torch.set_num_threads(3)
    try:
        with ME.engine_threads():
            assert torch.get_num_threads() == 1 and ME.parallel.workers() == 1
        assert torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(previous)


@pytest.mark.skipif(
    len(os.sched_getaffinity(0)) < 2 or not os.path.exists("/proc/stat"), reason="needs two CPUs and /proc/stat"
)
def test_free_cpus_sees_a_busy_process_and_not_this_one():
    share = ME.parallel._CpuShare()
    cpus = len(os.sched_getaffinity(0))
    share.free_cpus()  # the first call only takes the baseline
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.2)  # the interpreter starting
        share.free_cpus()
        end = time.monotonic() + 0.6
        while time.monotonic() < end:  # this process busy too: its own time must not count
            pass
        beside_busy = share.free_cpus()
    finally:
        busy.kill()
        busy.wait()
    assert beside_busy <= cpus - 1
    assert beside_busy >= 1


def test_free_cpus_subtracts_this_process_and_holds_each_measurement_for_a_while():
    readings = iter([(0.0, 0.0, 100.0), (1.0, 0.9, 102.0), (1.1, 1.0, 102.1), (2.0, 1.5, 102.6)])
    current = {}

    def advance():
        current["wall"], current["own"], current["busy"] = next(readings)
        return current["wall"]

    share = ME.parallel._CpuShare(clock=advance, own_time=lambda: current["own"])
    share._cpus = [0, 1]
    share._busy_seconds = lambda: current["busy"]
    assert share.free_cpus() == 2  # the baseline: nothing measured yet
    assert share.free_cpus() == 1  # 2.0 CPU-s busy in 1 s, 0.9 of them this process's: 1.1 CPUs taken
    assert share.free_cpus() == 1  # 0.1 s later: the last measurement stands
    assert share.free_cpus() == 2  # 0.6 CPU-s busy since the second reading, all of them this process's
