"""Benchmark of training throughput: samples/s of a training config's steps on its own rendered data.

``python -m eval.bench.training [--config YAML] [--quick] [--steps N] [--threads N] [--json PATH]``

Builds the trainer of ``--config`` (default: the shipped weights' config,
``loopclosure/configs/train_sim_multisensor.yaml``) on the first ``--sequences`` of its training URIs (their
scans rendered once into the config's cache), runs one warm-up step (compilation, caches), then ``--steps``
steps of the real recipe: per-element augmentation and preprocessing, the forward and backward passes, the
loss and the optimiser, with the config's ``data.loader_workers`` (``--loaders``) voxelising ahead in their own
processes. Figures: ``samples_per_s`` (wall), ``samples_per_cpu_s`` (samples per CPU second of this process,
all threads; the loader processes not counted), and ``data_s_per_sample`` (augmentation + preprocessing +
quantisation of the same batches, in this process) beside ``network_s_per_sample`` (wall per sample minus it:
meaningful without loaders).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch
import yaml

from eval.bench.common import machine_info, print_table, save_benchmark
from loopclosure.training.config import TrainConfig
from loopclosure.training.trainer import Trainer

SHIPPED_CONFIG = Path(__file__).resolve().parents[2] / "loopclosure" / "configs" / "train_sim_multisensor.yaml"


def build_trainer(config_path: Path, sequences: int, threads: int, out_dir: Path, loaders: int | None) -> Trainer:
    raw = yaml.safe_load(config_path.read_text())
    raw["data"]["train"] = raw["data"]["train"][:sequences]
    if loaders is not None:
        raw["data"]["loader_workers"] = loaders
    raw["out_dir"], raw["resume"], raw["threads"] = str(out_dir), False, threads
    trainer = Trainer(TrainConfig.model_validate(raw), quiet=True)
    trainer.fill_caches()
    return trainer


def measure(trainer: Trainer, steps: int) -> dict[str, float]:
    batches = trainer.sampler.batches()
    if len(batches) < steps + 1:
        raise SystemExit(f"only {len(batches)} batches in this data: ask for fewer --steps or more --sequences")
    trainer.train_step(batches[0], 0)
    timed = range(1, steps + 1)
    with trainer.voxel_source() as source:  # the loader processes, when the config has them
        voxel_batches = source.batches([trainer.batch_job(batches[step], step) for step in timed])
        wall, cpu = time.perf_counter(), time.process_time()
        for step, voxels in zip(timed, voxel_batches, strict=True):
            trainer.train_step(batches[step], step, voxels)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    samples = sum(len(b) for b in batches[1 : steps + 1])
    data = time.perf_counter()
    for step, batch in enumerate(batches[1 : steps + 1], start=1):
        trainer.batcher.batch(batch, seed=[trainer.config.seed, trainer.epoch, step])
    data = time.perf_counter() - data
    return {
        "samples": samples,
        "samples_per_s": samples / wall,
        "samples_per_cpu_s": samples / cpu,
        "data_s_per_sample": data / samples,
        "network_s_per_sample": max(wall - data, 0.0) / samples,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=SHIPPED_CONFIG, help="training YAML")
    parser.add_argument("--quick", action="store_true", help="3 steps on 8 sequences")
    parser.add_argument("--steps", type=int, default=None, help="timed steps (default 8, quick 3)")
    parser.add_argument("--sequences", type=int, default=None, help="training URIs used (default 16, quick 8)")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads(), help="torch / engine threads")
    parser.add_argument("--loaders", type=int, default=None, help="data.loader_workers (default: the config's)")
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = parser.parse_args(argv)
    steps = args.steps or (3 if args.quick else 8)
    sequences = args.sequences or (8 if args.quick else 16)
    with tempfile.TemporaryDirectory(prefix="bench-training-") as out_dir:
        trainer = build_trainer(args.config, sequences, args.threads, Path(out_dir), args.loaders)
        figures = measure(trainer, steps)
    figures["threads"] = args.threads
    figures["loader_workers"] = trainer.config.data.loader_workers
    rows = [[name, f"{value:.4g}"] for name, value in figures.items()]
    print_table(f"Training throughput ({args.config.name}, {steps} steps)", ["figure", "value"], rows)
    save_benchmark(args.json, figures, machine_info(args.threads))


if __name__ == "__main__":
    main()
