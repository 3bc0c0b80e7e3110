"""Training configuration (YAML <-> pydantic); every default is the paper's recipe (spec C.1) unless noted."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from loopclosure.config import YamlConfig
from loopclosure.training.augment import AugmentConfig


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class TestRegionConfig(_Strict):
    """A held-out rectangle; ``world`` limits it to one world (e.g. ``sim:campus?seed=101``), None: all."""

    box: tuple[float, float, float, float] = Field(description="x_min, y_min, x_max, y_max in metres")
    world: str | None = None


class DataConfig(_Strict):
    """Where the training scans come from and how tuples are built."""

    train: list[str] = Field(
        default_factory=list,
        description="sequence URIs; a sim:campus?sessions=N URI without session= stands for all its sessions",
    )
    val: list[str] = Field(default_factory=list, description="validation URIs (else: the test regions of train)")
    min_spacing_m: float = Field(5.0, description="keep one scan every this many metres along each sequence")
    take_every: int = Field(1, ge=1, description="then keep every k-th of those scans (a quick smaller set)")
    positive_radius_m: float = Field(10.0, description="positives lie within this distance (USyd/Oxford: 10)")
    non_negative_radius_m: float = Field(25.0, description="negatives lie beyond this (USyd 25, Oxford 50)")
    positives_same_sensor: bool = Field(
        False,
        description="positives only between scans of one LiDAR model (another model's scans of the place are "
        "neither positives nor negatives), and validation pairs only sessions of one model: the per-sensor "
        "protocol of eval.bench.recall. False: the paper's single-sensor setting, every near scan a positive",
    )
    test_regions: list[TestRegionConfig] = Field(default_factory=list, description="held-out places")
    test_buffer_m: float = Field(10.0, description="elements this close to a test region are dropped")
    cache_dir: str | None = Field(
        "~/.cache/loopclosure/train", description="cache of the read/rendered scans (None: no cache)"
    )
    cache_workers: int = Field(1, ge=1, description="processes that render / read scans into the cache")


class ModelConfig(_Strict):
    """The network: `loopclosure.models.minkunext.MinkUNeXtConfig` fields."""

    width: float = Field(1.0, description="channel multiplier (1.0: the authors' network)")
    decoder_stages: int = Field(3, description="3: the authors' (pool at stride 2); fewer is cheaper")
    out_channels: int = Field(512, description="descriptor length")
    keep_unused: bool = Field(True, description="build the authors' unused modules (their weights then load)")


class PreprocessSettings(_Strict):
    """`loopclosure.preprocess.PreprocessConfig` fields the trainer exposes."""

    coordinates: Literal["spherical", "cartesian"] = "spherical"
    feature: Literal["intensity", "ones"] = "intensity"
    quantization: tuple[float, float, float] | None = Field(
        None, description="voxel sizes; None: the sensor profile's or [0.1 m, 2 deg, 1.875 deg]"
    )
    shuffle: bool = Field(True, description="shuffle points before picking each voxel's first (the authors')")
    max_range: float | None = Field(None, description="metres; None: the sensor profile's")
    equalize: Literal["auto", "always", "never"] = Field(
        "auto", description="histogram-equalise intensity (auto: unless the sensor reports it in [0, 1])"
    )


class LossConfig(_Strict):
    tau: float = 0.01
    positives_per_query: int = 4
    similarity: Literal["euclidean", "cosine"] = "euclidean"


class OptimConfig(_Strict):
    lr: float = 1e-3
    weight_decay: float = Field(1e-4, description="coupled L2 (Adam, not AdamW), as the authors")
    milestones: list[int] = Field(default_factory=lambda: [250, 350], description="MultiStepLR epochs")
    gamma: float = 0.1


class TrainConfig(YamlConfig):
    """Everything a training run needs; `loopclosure train CONFIG` reads it from YAML."""

    kind = "training config"

    seed: int = 42
    epochs: int = 400
    batch_size: int = Field(2048, description="global batch (all ranks together), even")
    chunk_size: int = Field(16, description="clouds per forward pass (multi-staged backprop, BN population)")
    val_chunk_size: int = 16
    val_every: int = Field(1, description="validation recall every this many epochs (0: never)")
    device: str = Field("auto", description="auto: cuda when available, else cpu")
    threads: int | None = Field(None, description="torch CPU threads (None: torch's default)")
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
    data: DataConfig = Field(default_factory=DataConfig)
    model: ModelConfig = Field(default_factory=ModelConfig)
    preprocess: PreprocessSettings = Field(default_factory=PreprocessSettings)
    augment: AugmentConfig = Field(default_factory=AugmentConfig)
    loss: LossConfig = Field(default_factory=LossConfig)
    optim: OptimConfig = Field(default_factory=OptimConfig)
