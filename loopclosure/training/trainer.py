"""The training loop: tuples, sampler, multi-staged TSAP steps, validation, checkpoints, logs, DDP.

Launch with ``loopclosure train CONFIG`` on one process, or ``torchrun --nproc_per_node=K -m
loopclosure.training CONFIG`` for DDP (gloo on CPU, nccl on GPU): each rank embeds its contiguous share of
every global batch, the embeddings are all-gathered and the loss is over the global batch; only rank 0
writes checkpoints and logs. The final descriptor weights are `loopclosure.training.export`'s (`runner` writes
them once the last epoch is done).

Exact resumption: every random choice of an epoch (batches, augmentations, point shuffles) derives from
(seed, epoch, step, element) rather than from a running generator, and ``last.pt`` holds the model,
optimiser, scheduler, sampler and global RNG states and the position within the epoch, so 1 epoch + resume +
1 epoch equals 2 epochs bit for bit, and a run stopped between ``checkpoint_every_steps`` checkpoints loses
at most that many steps. Without a state to resume, ``init_weights`` warm-starts the model from a checkpoint.
``last.pt`` holds tensors, dicts, lists, numbers and strings only (numpy's RNG state as a dict of numbers), so
it is read back with ``torch.load(weights_only=True)``: resuming from a file cannot run code (a ``last.pt`` of
an older version, with numpy's state as an array, still resumes: numpy arrays are admitted, nothing else).

A file named ``PAUSE`` in ``out_dir`` holds the run before its next step until the file is removed (for
timing benchmarks on a machine the run shares).
"""

from __future__ import annotations

import csv
import random
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from rich.console import Console

from loopclosure.training import distributed
from loopclosure.training.augment import Augmenter
from loopclosure.training.config import TrainConfig
from loopclosure.training.data import BatchPrefetcher, ScanSet, VoxelBatcher, chunked, collate, scan_set
from loopclosure.training.loss import TruncatedSmoothAP
from loopclosure.training.multistage import embed, multistaged_step
from loopclosure.training.sampler import PositivePairBatchSampler
from loopclosure.training.tuples import RegionSplit, TestRegion, build_tuples, split_test_regions
from loopclosure.training.validation import cross_session_recall
from odometry.base.errors import ConfigError, WeightsError
from odometry.base.files import atomic_write
from odometry.base.progress import progress_bar

LOG_FIELDS = [
    "epoch", "steps", "samples", "loss", "ap", "batch_recall1", "val_recall1", "val_recall1pct", "lr",
    "epoch_s", "samples_per_s",
]  # fmt: skip
console = Console()


def open_sources(uris: list[str]) -> list:
    """Sequences of the URIs; ``sim:campus?sessions=N`` without ``session=`` expands to its N sessions."""
    from odometry.datasets import open_sequence, parse_uri
    from odometry.sim import open_sessions

    sequences = []
    for uri in uris:
        parsed = parse_uri(uri)
        if parsed.scheme == "sim" and "sessions" in parsed.options and "session" not in parsed.options:
            sequences.extend(open_sessions(uri))
        else:
            sequences.append(open_sequence(uri))
    return sequences


def resolve_weights(name: str) -> Path:
    """``default`` names the installed default weights; anything else is a path."""
    from loopclosure.descriptor import DEFAULT_WEIGHTS

    return Path(DEFAULT_WEIGHTS) if name == "default" else Path(name).expanduser()


def pick_device(name: str) -> str:
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return name


def build_model(config: TrainConfig) -> torch.nn.Module:
    from loopclosure.models.minkunext import MinkUNeXt

    return MinkUNeXt(config.model, seed=config.seed)


# The global numpy / python generators are saved and seeded because user code and libraries may draw from
# them; this library's own randomness uses seeded Generators.
def rng_states() -> dict:
    """The global generators' states in types ``torch.load(weights_only=True)`` reads (no numpy array)."""
    name, keys, position, has_gauss, cached_gaussian = np.random.get_state(legacy=True)  # noqa: NPY002
    numpy_state = {
        "name": name,
        "keys": keys.tolist(),
        "position": int(position),
        "has_gauss": int(has_gauss),
        "cached_gaussian": float(cached_gaussian),
    }
    states = {"torch": torch.get_rng_state(), "numpy": numpy_state, "python": random.getstate()}
    if torch.cuda.is_available():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def set_rng_states(states: dict) -> None:
    """Restore `rng_states` (or the legacy tuple of numpy's state that older checkpoints hold)."""
    torch.set_rng_state(states["torch"])
    numpy_state = states["numpy"]
    if isinstance(numpy_state, dict):
        numpy_state = (
            numpy_state["name"],
            np.asarray(numpy_state["keys"], dtype=np.uint32),
            numpy_state["position"],
            numpy_state["has_gauss"],
            numpy_state["cached_gaussian"],
        )
    np.random.set_state(numpy_state)  # noqa: NPY002
    random.setstate(states["python"])
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002
    torch.manual_seed(seed)


class _InlineBatches:
    """``BatchPrefetcher``'s interface over the batcher of this process."""

    def __init__(self, batcher: VoxelBatcher):
        self.batcher = batcher

    def batches(self, jobs):
        for indices, seed, offset in jobs:
            yield self.batcher.batch(indices, seed=seed, offset=offset)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        return None


@dataclass
class EpochProgress:
    """Steps done in the current epoch and their running figures (saved with mid-epoch checkpoints)."""

    steps: int = 0
    samples: int = 0
    losses: list[float] = field(default_factory=list)
    stats: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0


@dataclass
class EpochResult:
    epoch: int
    steps: int
    samples: int
    loss: float
    stats: dict
    seconds: float


class Trainer:
    """One training run. ``model`` / ``sequences`` / ``val_sequences`` override what the config would build
    or open (tests pass small synthetic ones)."""

    def __init__(
        self,
        config: TrainConfig,
        model: torch.nn.Module | None = None,
        sequences: list | None = None,
        val_sequences: list | None = None,
        quiet: bool = False,
    ) -> None:
        self.config = config
        self.quiet = quiet
        self.device = pick_device(config.device)
        self.dist = distributed.init_from_env(self.device)
        if self.dist.enabled and self.device.startswith("cuda"):
            self.device = f"cuda:{self.dist.local_rank}"
        if config.threads:
            torch.set_num_threads(config.threads)
        if config.batch_size % (2 * self.dist.world_size):
            raise ConfigError(f"batch_size {config.batch_size} must split into pairs over {self.dist.world_size} ranks")
        seed_everything(config.seed)
        self.out_dir = Path(config.out_dir).expanduser()

        self.train_set, self.val_set = self._scan_sets(sequences, val_sequences)
        self.tuples = build_tuples(
            self.train_set.place_positions(),
            config.data.positive_radius_m,
            config.data.non_negative_radius_m,
            self.train_set.sensor_labels() if config.data.positives_same_sensor else None,
        )
        self.sampler = PositivePairBatchSampler(
            self.tuples,
            config.batch_size,
            seed=config.seed,
            multiple_of=2 * self.dist.world_size,
            worlds=self.train_set.world(),
            worlds_per_batch=config.data.worlds_per_batch,
        )
        augmenter = Augmenter(config.augment) if config.augment.enabled else None
        self.batcher = VoxelBatcher(self.train_set, config.preprocessing(shuffle=True), augmenter)
        self.val_batcher = VoxelBatcher(self.val_set, config.preprocessing(shuffle=False)) if self.val_set else None
        self.loss_fn = TruncatedSmoothAP(config.loss.tau, config.loss.positives_per_query, config.loss.similarity)

        self.model = (model if model is not None else build_model(config)).to(self.device)
        self.optimizer = torch.optim.Adam(
            self.model.parameters(), lr=config.optim.lr, weight_decay=config.optim.weight_decay
        )
        self.scheduler = torch.optim.lr_scheduler.MultiStepLR(
            self.optimizer, milestones=config.optim.milestones, gamma=config.optim.gamma
        )
        self.epoch = 0  # epochs completed
        self.progress = EpochProgress()  # of the epoch under way
        if config.resume and (self.out_dir / "last.pt").is_file():
            self.load_state(self.out_dir / "last.pt")
        elif config.init_weights:
            self.warm_start(resolve_weights(config.init_weights))
        self.ddp_model = distributed.wrap_model(self.model, self.dist)

    # data ---------------------------------------------------------------------------------------------
    def _scan_sets(self, sequences, val_sequences) -> tuple[ScanSet, ScanSet | None]:
        data = self.config.data
        if sequences is None:
            if not data.train:
                raise ConfigError("the training config lists no data.train URI")
            sequences = open_sources(data.train)
        scans = scan_set(sequences, data.min_spacing_m, data.cache_dir)
        if data.take_every > 1:
            scans = scans.subset(np.arange(0, len(scans), data.take_every))
        split = self._split(scans)
        if len(split.train) == 0:
            raise ConfigError("no training element left outside the test regions and their buffer")
        if val_sequences is None and data.val:
            val_sequences = open_sources(data.val)
        if val_sequences:
            val = scan_set(val_sequences, data.min_spacing_m, data.cache_dir)
        else:
            val = scans.subset(split.test) if len(split.test) else None
        return scans.subset(split.train), val

    def _split(self, scans: ScanSet) -> RegionSplit:
        """Test-region split world by world (each region applies to its world, or to all)."""
        data, world = self.config.data, scans.world()
        unknown = {r.world for r in data.test_regions if r.world is not None} - set(scans.worlds)
        if unknown:
            raise ConfigError(f"test regions name worlds {sorted(unknown)} that no sequence is in: {scans.worlds}")
        parts = {"train": [], "test": [], "dropped": []}
        for w, name in enumerate(scans.worlds):
            ids = np.flatnonzero(world == w)
            regions = [TestRegion(*r.box) for r in data.test_regions if r.world in (None, name)]
            split = split_test_regions(scans.positions[ids], regions, data.test_buffer_m)
            for key in parts:
                parts[key].append(ids[getattr(split, key)])
        return RegionSplit(**{key: np.sort(np.concatenate(v)) for key, v in parts.items()})

    def fill_caches(self) -> None:
        """Read (render) every scan once so epochs only load them; rank 0 only, the others wait."""
        if self.dist.is_main:
            for name, scans in (("train", self.train_set), ("val", self.val_set)):
                if scans is None or scans.cache_dir is None:
                    continue
                with progress_bar(transient=self.quiet) as bar:
                    task = bar.add_task(f"caching {name} scans", total=len(scans), unit="scans")
                    scans.fill_cache(
                        lambda n, task=task: bar.advance(task, n),
                        self.config.data.cache_workers,
                        int(self.config.data.cache_reserve_gb * 1024**3),
                    )
        if self.dist.enabled:
            torch.distributed.barrier()

    def _chunks(self, voxels: list) -> list:
        return [collate(part, self.device) for part in chunked(voxels, self.config.chunk_size)]

    # training -----------------------------------------------------------------------------------------
    def train_epoch(self, deadline: float | None = None) -> EpochResult | None:
        """One epoch (the rest of it after a mid-epoch resume); None when ``deadline`` (``time.monotonic``)
        passed first, after the state of the last step was saved."""
        epoch, progress = self.epoch, self.progress
        self.sampler.set_epoch(epoch)
        batches = self.sampler.batches()
        if not batches:
            raise ConfigError("the sampler produced no batch: too few elements with positives")
        total = sum(len(b) for b in batches)
        start = time.perf_counter() - progress.seconds
        every = self.config.checkpoint_every_steps
        steps = range(progress.steps, len(batches))
        with progress_bar(transient=self.quiet or not self.dist.is_main) as bar, self.voxel_source() as source:
            task = bar.add_task(f"epoch {epoch + 1}/{self.config.epochs}", total=total, unit="samples")
            bar.update(task, completed=progress.samples)
            voxel_batches = source.batches([self.batch_job(batches[step], step) for step in steps])
            for step, voxels in zip(steps, voxel_batches, strict=True):
                self._wait_while_paused()
                batch = batches[step]
                loss, stats = self.train_step(batch, step, voxels)
                progress.steps, progress.samples = step + 1, progress.samples + len(batch)
                progress.losses.append(loss)
                for key, value in stats.items():
                    progress.stats[key] = progress.stats.get(key, 0.0) + value
                progress.seconds = time.perf_counter() - start
                bar.update(task, advance=len(batch), description=f"epoch {epoch + 1} loss {loss:.4f}")
                if self.dist.is_main and not self.quiet and not console.is_terminal:
                    # A log file gets no live bar: one line per step instead.
                    rate = progress.samples / max(progress.seconds, 1e-9)
                    console.print(
                        f"epoch {epoch + 1} step {step + 1}/{len(batches)} loss {loss:.4f} {rate:.2f} samples/s"
                    )
                out_of_time = deadline is not None and time.monotonic() >= deadline and progress.steps < len(batches)
                if every and progress.steps % every == 0 and progress.steps < len(batches) or out_of_time:
                    if self.dist.is_main:
                        self.save_state(self.out_dir / "last.pt")
                if out_of_time:
                    return None
        self.scheduler.step()
        self.epoch += 1
        self.progress = EpochProgress()
        stats = {k: v / len(batches) for k, v in progress.stats.items()}
        return EpochResult(epoch + 1, len(batches), total, float(np.mean(progress.losses)), stats, progress.seconds)

    def _wait_while_paused(self) -> None:
        """Hold while ``out_dir/PAUSE`` exists; ``out_dir/PAUSED`` tells whoever paused the run that it holds."""
        pause, paused = self.out_dir / "PAUSE", self.out_dir / "PAUSED"
        if not pause.exists():
            return
        if self.dist.is_main and not self.quiet:
            console.print(f"paused while {pause} exists")
        paused.touch()
        try:
            while pause.exists():
                time.sleep(1.0)
        finally:
            paused.unlink(missing_ok=True)

    def batch_job(self, batch: list[int], step: int) -> tuple[list[int], list[int], int]:
        """This rank's share of a global batch as ``VoxelBatcher.batch`` arguments (indices, seed, offset)."""
        rows = distributed.local_rows(len(batch), self.dist)
        return list(batch[rows]), [self.config.seed, self.epoch, step], rows.start

    def voxel_source(self):
        """Worker processes that voxelise ahead (``data.loader_workers``), else the batcher in this process."""
        if self.config.data.loader_workers:
            return BatchPrefetcher(self.batcher, self.config.data.loader_workers)
        return _InlineBatches(self.batcher)

    def train_step(self, batch: list[int], step: int, voxels: list | None = None) -> tuple[float, dict]:
        if voxels is None:
            indices, seed, offset = self.batch_job(batch, step)
            voxels = self.batcher.batch(indices, seed=seed, offset=offset)
        positives, negatives = self.tuples.masks(batch)

        def loss_fn(embeddings):
            return self.loss_fn(embeddings, positives, negatives)

        return multistaged_step(self.ddp_model, self._chunks(voxels), loss_fn, self.optimizer)

    @torch.no_grad()
    def embed_set(self, batcher: VoxelBatcher, indices: np.ndarray | None = None) -> np.ndarray:
        """Descriptors of elements of a set, eval mode, no augmentation."""
        indices = np.arange(len(batcher.scans)) if indices is None else indices
        self.model.eval()
        out = []
        for part in chunked(list(indices), self.config.val_chunk_size):
            out.append(embed(self.model, collate(batcher.batch(part), self.device)).float().cpu().numpy())
        return np.concatenate(out)

    def validation_inputs(self) -> tuple:
        """(embeddings, positions, sessions, radius, groups) of the validation set, for `validation` functions."""
        groups = self.val_set.sensor_labels() if self.config.data.positives_same_sensor else None
        return (
            self.embed_set(self.val_batcher),
            self.val_set.place_positions(),
            self.val_set.session(),
            self.config.data.positive_radius_m,
            groups,
        )

    def validate(self) -> dict[str, float]:
        if self.val_batcher is None or not self.dist.is_main:
            return {}
        return cross_session_recall(*self.validation_inputs())

    def run(self, max_epochs: int | None = None, deadline: float | None = None) -> list[EpochResult]:
        """Train until ``config.epochs`` (or ``max_epochs`` more epochs, or until ``deadline`` on
        ``time.monotonic``, resumable from last.pt); returns the epochs completed here."""
        self.fill_caches()
        results = []
        if self.dist.is_main and not self.quiet:
            console.print(
                f"training on {len(self.train_set)} scans ({self.dist.world_size} process(es), {self.device}); "
                f"validation on {0 if self.val_set is None else len(self.val_set)}; from epoch {self.epoch}"
            )
        while self.epoch < self.config.epochs and (max_epochs is None or len(results) < max_epochs):
            result = self.train_epoch(deadline)
            if result is None:
                break
            val = {}
            if self.config.val_every and result.epoch % self.config.val_every == 0:
                val = self.validate()
            if self.dist.is_main:
                self.log(result, val)
                self.save_state(self.out_dir / "last.pt")
            results.append(result)
        return results

    @property
    def finished(self) -> bool:
        """Every epoch of the config is done."""
        return self.epoch >= self.config.epochs

    # outputs ------------------------------------------------------------------------------------------
    def log(self, result: EpochResult, val: dict) -> None:
        row = {
            "epoch": result.epoch,
            "steps": result.steps,
            "samples": result.samples,
            "loss": f"{result.loss:.6f}",
            "ap": f"{result.stats.get('ap', float('nan')):.6f}",
            "batch_recall1": f"{result.stats.get('recall1', float('nan')):.4f}",
            "val_recall1": f"{val.get('recall1', float('nan')):.2f}",
            "val_recall1pct": f"{val.get('recall1pct', float('nan')):.2f}",
            "lr": f"{self.optimizer.param_groups[0]['lr']:.3g}",
            "epoch_s": f"{result.seconds:.1f}",
            "samples_per_s": f"{result.samples / max(result.seconds, 1e-9):.2f}",
        }
        path = self.out_dir / "log.csv"
        path.parent.mkdir(parents=True, exist_ok=True)
        new = not path.exists()
        with open(path, "a", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=LOG_FIELDS)
            if new:
                writer.writeheader()
            writer.writerow(row)
        self._tensorboard(result, val)
        if not self.quiet:
            console.print("  ".join(f"{k}={v}" for k, v in row.items()))

    def _tensorboard(self, result: EpochResult, val: dict) -> None:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # TensorBoard is optional; log.csv has the same numbers
            return
        if not hasattr(self, "_tb"):
            self._tb = SummaryWriter(str(self.out_dir / "tensorboard"))
        self._tb.add_scalar("train/loss", result.loss, result.epoch)
        for key, value in {**{f"train/{k}": v for k, v in result.stats.items()}, **val}.items():
            self._tb.add_scalar(key, value, result.epoch)

    def state(self) -> dict:
        return {
            "epoch": self.epoch,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "sampler": self.sampler.state_dict(),
            "progress": asdict(self.progress),
            "rng": rng_states(),
            "config": self.config.model_dump(mode="json"),
            "header": self.config.descriptor_header(self.epoch),
        }

    def save_state(self, path: Path) -> None:
        with atomic_write(path, "wb") as handle:
            torch.save(self.state(), handle)

    def load_state(self, path: Path) -> None:
        from loopclosure.models.checkpoint import read_torch_file

        state = read_torch_file(path, self.device, "training checkpoint", numpy_arrays=True)
        try:
            self.model.load_state_dict(state["model"])
            self.optimizer.load_state_dict(state["optimizer"])
            self.scheduler.load_state_dict(state["scheduler"])
            self.sampler.load_state_dict(state["sampler"])
            set_rng_states(state["rng"])
            self.epoch = int(state["epoch"])
            self.progress = EpochProgress(**state.get("progress", {}))
        except (OSError, KeyError, RuntimeError, ValueError, TypeError, IndexError) as err:
            raise WeightsError(f"cannot resume from this training checkpoint: {err!r}", path=path) from err

    def warm_start(self, path: Path) -> None:
        """The model's weights from a descriptor checkpoint (its header must describe this architecture)."""
        from loopclosure.models.checkpoint import load_checkpoint

        checkpoint = load_checkpoint(path)
        try:
            self.model.load_state_dict(checkpoint.model.state_dict())
        except RuntimeError as err:
            raise WeightsError(f"these weights do not fit the configured model: {err}", path=path) from err
