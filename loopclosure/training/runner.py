"""Running a training to its end: the epochs, then the descriptor weights (`loopclosure.training.export`).

``loopclosure train CONFIG`` and ``python -m loopclosure.training CONFIG`` (what torchrun launches) call `train`.
"""

from __future__ import annotations

from loopclosure.training.config import TrainConfig
from loopclosure.training.export import save_final_weights
from loopclosure.training.trainer import EpochResult, Trainer
from odometry.base.errors import ConfigError


def run_training(trainer: Trainer, max_epochs: int | None = None, deadline: float | None = None) -> list[EpochResult]:
    """``trainer.run(max_epochs, deadline)``; once the config's last epoch is done, rank 0 writes the final
    weights."""
    results = trainer.run(max_epochs, deadline)
    if trainer.finished and trainer.dist.is_main:
        save_final_weights(trainer)
    return results


def train(config_path: str, epochs: int | None = None) -> list[EpochResult]:
    """Train as the YAML says (resuming from out_dir/last.pt when present), then write the final weights."""
    config = TrainConfig.from_yaml(config_path)
    if epochs is not None:
        if epochs < 1:
            raise ConfigError(f"epochs must be >= 1, got {epochs}", path=config_path)
        config = config.model_copy(update={"epochs": epochs})
    return run_training(Trainer(config))
