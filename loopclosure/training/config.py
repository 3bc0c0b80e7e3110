"""Training configuration (YAML <-> pydantic); every default is the paper's recipe (spec C.1) unless noted.

The network and its input are configured by their own configs, embedded as they are: ``model`` is a
`loopclosure.models.minkunext.MinkUNeXtConfig` and ``preprocess`` a `loopclosure.preprocess.PreprocessConfig`
(a section lists the fields it changes; the others keep those configs' defaults).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Literal

from pydantic import Field, field_validator

from loopclosure.models.minkunext import MinkUNeXtConfig
from loopclosure.preprocess import PreprocessConfig
from loopclosure.training.augment import AugmentConfig
from odometry.base.config import YamlConfig


class TestRegionConfig(YamlConfig):
    """A held-out rectangle; ``world`` limits it to one world (e.g. ``sim:campus?seed=101``), None: all."""

    box: tuple[float, float, float, float] = Field(description="x_min, y_min, x_max, y_max in metres")
    world: str | None = None


class DataConfig(YamlConfig):
    """Where the training scans come from and how tuples are built."""

    train: list[str] = Field(
        default_factory=list,
        description="sequence URIs; a sim:campus?sessions=N URI without session= stands for all its sessions",
    )
    val: list[str] = Field(default_factory=list, description="validation URIs (else: the test regions of train)")
    min_spacing_m: float = Field(5.0, ge=0, description="keep one scan every this many metres along each sequence")
    take_every: int = Field(1, ge=1, description="then keep every k-th of those scans (a quick smaller set)")
    positive_radius_m: float = Field(10.0, gt=0, description="positives lie within this distance (USyd/Oxford: 10)")
    non_negative_radius_m: float = Field(25.0, gt=0, description="negatives lie beyond this (USyd 25, Oxford 50)")
    positives_same_sensor: bool = Field(
        False,
        description="positives only between scans of one LiDAR model (another model's scans of the place are "
        "neither positives nor negatives), and validation pairs only sessions of one model: the per-sensor "
        "protocol of eval.bench.recall. False: the paper's single-sensor setting, every near scan a positive",
    )
    worlds_per_batch: int = Field(
        0,
        ge=0,
        description="draw each batch's pairs from this many worlds, in equal shares, so that the negatives a "
        "query meets are places of its own world, as in retrieval (0: from all worlds at random, the paper's)",
    )
    test_regions: list[TestRegionConfig] = Field(default_factory=list, description="held-out places")
    test_buffer_m: float = Field(10.0, ge=0, description="elements this close to a test region are dropped")
    cache_dir: str | None = Field(
        "~/.cache/loopclosure/train", description="cache of the read/rendered scans (None: no cache)"
    )
    cache_workers: int = Field(1, ge=1, description="processes that render / read scans into the cache")
    cache_reserve_gb: float = Field(
        5.0, ge=0, description="free space (GB) caching leaves on the cache's disk: it refuses to start otherwise"
    )
    loader_workers: int = Field(
        0, ge=0, description="processes that augment and voxelise the next batches while a step trains (0: inline)"
    )


class LossConfig(YamlConfig):
    tau: float = Field(0.01, gt=0)
    positives_per_query: int = Field(4, ge=1)
    similarity: Literal["euclidean", "cosine"] = "euclidean"


class OptimConfig(YamlConfig):
    lr: float = Field(1e-3, gt=0)
    weight_decay: float = Field(1e-4, ge=0, description="coupled L2 (Adam, not AdamW), as the authors")
    milestones: list[int] = Field(default_factory=lambda: [250, 350], description="MultiStepLR epochs")
    gamma: float = Field(0.1, gt=0)


class TrainConfig(YamlConfig):
    """Everything a training run needs; `loopclosure train CONFIG` reads it from YAML."""

    kind = "training config"

    seed: int = 42
    epochs: int = Field(400, ge=1)
    batch_size: int = Field(2048, ge=2, description="global batch (all ranks together), even")
    chunk_size: int = Field(16, ge=1, description="clouds per forward pass (multi-staged backprop, BN population)")
    val_chunk_size: int = Field(16, ge=1)
    val_every: int = Field(1, ge=0, description="validation recall every this many epochs (0: never)")
    device: str = Field("auto", description="auto: cuda when available, else cpu")
    threads: int | None = Field(None, ge=1, description="torch CPU threads (None: torch's default)")
    out_dir: str = Field("runs/minkunext-si", description="checkpoints, log.csv, final weights")
    final_weights: str | None = Field(None, description="also write the final model here (with header)")
    resume: bool = Field(True, description="continue from out_dir/last.pt when it exists")
    init_weights: str | None = Field(
        None,
        description="warm start: the model's weights from this checkpoint ('default': the installed default "
        "weights) when there is no state to resume",
    )
    checkpoint_every_steps: int = Field(
        0, ge=0, description="also save last.pt every this many steps (0: at the end of each epoch only)"
    )
    shuffle_points: bool = Field(
        True,
        description="shuffle each training scan (its own seed) before picking each voxel's first point, as the "
        "authors do; validation and the exported weights keep the input order",
    )
    data: DataConfig = Field(default_factory=DataConfig)
    model: MinkUNeXtConfig = Field(default_factory=MinkUNeXtConfig, description="the network (MinkUNeXtConfig)")
    preprocess: PreprocessConfig = Field(
        default_factory=PreprocessConfig, description="scan -> network input (PreprocessConfig)"
    )
    augment: AugmentConfig = Field(default_factory=AugmentConfig)
    loss: LossConfig = Field(default_factory=LossConfig)
    optim: OptimConfig = Field(default_factory=OptimConfig)

    def preprocessing(self, shuffle: bool) -> PreprocessConfig:
        """``preprocess``; with ``shuffle`` (training batches) and ``shuffle_points``, shuffled (the batcher draws
        each scan's seed)."""
        return replace(self.preprocess, shuffle_seed=0 if (shuffle and self.shuffle_points) else None)

    def sensors(self) -> list[str]:
        """The LiDAR models the training URIs name (``sensor=``)."""
        from odometry.datasets import parse_uri

        return sorted({parse_uri(uri).option("sensor") for uri in self.data.train} - {None})

    def descriptor_header(self, epochs_done: int) -> dict:
        """The descriptor checkpoint header fields (``loopclosure.models.checkpoint``) of this run's model after
        ``epochs_done`` epochs: its model config, preprocessing and sensors. Training states carry it, so that a
        ``last.pt`` loads as the descriptor it trains."""
        sequences = f"{len(self.data.train)} sequences ({', '.join(self.data.train[:2])}, ...)"
        return {
            "model_config": self.model.to_dict(),
            "preprocess_config": self.preprocessing(shuffle=False).to_dict(),
            "sensors": self.sensors(),
            "training_data": f"{sequences}; {epochs_done} of {self.epochs} epochs, batch {self.batch_size}",
        }

    @field_validator("preprocess")
    @classmethod
    def _no_fixed_shuffle(cls, value: PreprocessConfig) -> PreprocessConfig:
        if value.shuffle_seed is not None:
            raise ValueError("training draws a shuffle seed per scan: set shuffle_points, not preprocess.shuffle_seed")
        return value
