"""The prepared GPU session: check the engine on CUDA against the CPU, time it, then train on the GPU.

``python -m eval.bench.gpu --out DIR [--minutes 7] [--config YAML] [--device cuda] [--json PATH]``

Meant to run as one command whenever a GPU is at hand (``make gpu-wheels`` first puts the few packages a bare
CUDA image lacks into ``.whl/``; see the README). In order:

1. **Engine check**: a network with every layer kind (stem k5, strided k2, submanifold k3, transposed k2,
   1x1, batch and layer norms, GeM), forward and backward on the CPU and on ``--device``; the largest
   difference of the outputs and gradients (``max_abs_diff_cuda_vs_cpu``) and whether two GPU runs agree bit for
   bit (``cuda_bit_identical_runs``).
2. **Timing**: the full-width MinkUNeXt-SI (43.5 M parameters) on a 23,000-point 64-beam scan, median ms per
   forward on the device (``ms_23k_full_forward``) against the paper's < 25 ms on an RTX 3090, and per
   forward + backward (``ms_23k_full_train``).
3. **Training**: ``--config`` (default: the campaign config, warm-started from the installed weights) on the
   device for ``--minutes``, scans rendered into ``--cache`` (``DIR/cache``) by every core, checkpoints in ``DIR/run``
   (``last.pt`` resumes exactly); the model at the end is exported to ``DIR/run/weights.pt`` with its header,
   beside ``log.csv``. Figures: ``train_samples``, ``train_samples_per_s``.

Every figure also goes to ``DIR/gpu.json``.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import torch
import yaml

from eval.bench.common import machine_info, median_time, print_table, save_benchmark
from eval.bench.descriptor import synthetic_scan

CAMPAIGN_CONFIG = Path(__file__).resolve().parents[2] / "loopclosure" / "configs" / "campaign_sim_multisensor.yaml"
PAPER_ANCHOR_MS_23K = 25.0


def engine_check(device: str) -> dict[str, float]:
    """Outputs and gradients of every layer kind on the CPU and on ``device``."""
    from loopclosure import sparse as ME

    def run(on: str) -> list[torch.Tensor]:
        torch.manual_seed(0)
        net = torch.nn.ModuleList(
            [
                ME.MinkowskiConvolution(1, 16, kernel_size=5),
                ME.MinkowskiBatchNorm(16),
                ME.MinkowskiConvolution(16, 32, kernel_size=2, stride=2),
                ME.MinkowskiConvolution(32, 128, kernel_size=3),
                ME.MinkowskiLayerNorm(128),
                ME.MinkowskiConvolution(128, 32, kernel_size=1, bias=True),
                ME.MinkowskiConvolutionTranspose(32, 16, kernel_size=2, stride=2),
            ]
        ).to(on)
        points, _ = synthetic_scan()
        coordinates = ME.batched_coordinates([ME.sparse_quantize(points[:20000], quantization_size=0.2)]).to(on)
        features = torch.rand(len(coordinates), 1, generator=torch.Generator().manual_seed(1)).to(on)
        features.requires_grad_()
        x = ME.SparseTensor(features, coordinates)
        stem = net[1](net[0](x))
        y = net[5](net[4](net[3](net[2](stem))))
        out = ME.global_pool(ME.cat(net[6](y), stem), "gem")
        out.square().sum().backward()
        return [out.detach(), features.grad] + [p.grad for p in net.parameters()]

    cpu, gpu, again = run("cpu"), run(device), run(device)
    return {
        "max_abs_diff_cuda_vs_cpu": max(float((a - b.cpu()).abs().max()) for a, b in zip(cpu, gpu, strict=True)),
        "cuda_bit_identical_runs": float(all(torch.equal(a, b) for a, b in zip(gpu, again, strict=True))),
    }


def synchronize(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def full_width_timing(device: str, repeats: int = 10) -> dict[str, float]:
    from loopclosure.descriptor import load_descriptor
    from loopclosure.models.minkunext import MinkUNeXtConfig

    points, intensity = synthetic_scan()
    keep = np.sort(np.random.default_rng(0).choice(len(points), 23000, replace=False))
    descriptor = load_descriptor(
        "minkunext-si", weights=None, random_init=True, seed=0, model_config=MinkUNeXtConfig(), sensor="hdl64",
        device=device,
    )  # fmt: skip
    voxels = descriptor.voxelize([(points[keep], intensity[keep])])
    from loopclosure.training.data import collate

    def forward() -> None:
        descriptor.embed(voxels)
        synchronize(device)

    def train_step() -> None:
        model = descriptor.model.train()
        model(collate(voxels, device)).square().sum().backward()
        model.zero_grad(set_to_none=True)
        synchronize(device)

    figures = {
        "ms_23k_full_forward": median_time(forward, repeats) * 1e3,
        "ms_23k_full_train": median_time(train_step, repeats) * 1e3,
    }
    descriptor.model.eval()
    figures["voxels_23k"] = float(len(voxels[0].coordinates))
    figures["paper_anchor_ratio"] = figures["ms_23k_full_forward"] / PAPER_ANCHOR_MS_23K
    return figures


def train(config_path: Path, out: Path, cache: Path, device: str, minutes: float, workers: int) -> dict[str, float]:
    from loopclosure.training.config import TrainConfig
    from loopclosure.training.export import export_weights
    from loopclosure.training.runner import run_training
    from loopclosure.training.trainer import Trainer

    raw = yaml.safe_load(config_path.read_text())
    raw.update(device=device, threads=None, out_dir=str(out / "run"))
    raw["data"].update(cache_dir=str(cache), cache_workers=workers)
    trainer = Trainer(TrainConfig.model_validate(raw))
    resumed_samples = trainer.progress.samples  # of the epoch under way, when last.pt was resumed
    trainer.fill_caches()
    start = time.monotonic()
    results = run_training(trainer, deadline=start + 60.0 * minutes)
    seconds = time.monotonic() - start
    samples = sum(r.samples for r in results) + trainer.progress.samples - resumed_samples
    if (out / "run" / "last.pt").is_file():
        export_weights(out / "run" / "last.pt", out / "run" / "weights.pt")
    return {"train_samples": float(samples), "train_samples_per_s": samples / max(seconds, 1e-9)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="folder for the run, its cache and gpu.json")
    parser.add_argument("--device", default="cuda", help="torch device (cpu runs the same steps, for a dry run)")
    parser.add_argument("--minutes", type=float, default=7.0, help="training time on the device")
    parser.add_argument("--config", type=Path, default=CAMPAIGN_CONFIG, help="training YAML")
    parser.add_argument("--workers", type=int, default=None, help="rendering processes (default: every core)")
    parser.add_argument("--cache", type=Path, default=None, help="rendered scans (default: OUT/cache)")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    parser.add_argument("--engine-only", action="store_true", help="skip the training (steps 1-2 only)")
    args = parser.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit("no CUDA device here: run on a GPU machine, or --device cpu for a dry run")
    args.out.mkdir(parents=True, exist_ok=True)
    workers = args.workers or len(os.sched_getaffinity(0))
    figures = {**engine_check(args.device), **full_width_timing(args.device)}
    print_table(f"Engine on {args.device}", ["figure", "value"], [[k, f"{v:.4g}"] for k, v in figures.items()])
    if not args.engine_only:
        cache = args.cache or args.out / "cache"
        figures.update(train(args.config, args.out, cache, args.device, args.minutes, workers))
    print_table(f"GPU session ({args.device})", ["figure", "value"], [[k, f"{v:.4g}"] for k, v in figures.items()])
    for path in {args.out / "gpu.json", args.json} - {None}:
        save_benchmark(path, figures, machine_info())


if __name__ == "__main__":
    main()
