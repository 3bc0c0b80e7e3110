"""What a training run leaves behind: descriptor weights with their header, loop threshold included.

The loop threshold (`calibrate_loop_threshold`) is the ``LOOP_THRESHOLD_QUANTILE`` of the descriptor distances
from each validation query to its closest true match in the other sessions: the detector then lets that share
of true revisits through to ICP verification, on the scale these weights give.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from loopclosure.training.config import TrainConfig
from loopclosure.training.validation import true_match_distances
from odometry.base.errors import WeightsError
from odometry.base.files import atomic_write

if TYPE_CHECKING:
    from loopclosure.training.trainer import Trainer

#: The share of the validation set's true matches that the shipped loop threshold lets through to ICP.
LOOP_THRESHOLD_QUANTILE = 0.95


def calibrate_loop_threshold(trainer: Trainer) -> float | None:
    """The LOOP_THRESHOLD_QUANTILE of the validation true-match descriptor distances (None without them)."""
    if trainer.val_batcher is None:
        return None
    distances = true_match_distances(*trainer.validation_inputs())
    return float(np.quantile(distances, LOOP_THRESHOLD_QUANTILE)) if len(distances) else None


def save_final_weights(trainer: Trainer) -> None:
    """``final.pt`` in out_dir (and ``final_weights``): a descriptor checkpoint with its header (a network other
    than MinkUNeXt, e.g. a test's, as a bare state_dict)."""
    from loopclosure.models.checkpoint import save_checkpoint
    from loopclosure.models.minkunext import MinkUNeXt

    config = trainer.config
    targets = [trainer.out_dir / "final.pt"] + ([Path(config.final_weights)] if config.final_weights else [])
    scans = trainer.train_set
    sensors = sorted({scans.sensor(i).name for i in np.unique(scans.source, return_index=True)[1]})
    network = isinstance(trainer.model, MinkUNeXt)
    threshold = calibrate_loop_threshold(trainer) if network else None
    for target in targets:
        if network:
            save_checkpoint(
                target, trainer.model, config.preprocessing(shuffle=False), sensors, describe_data(trainer), threshold
            )
        else:
            with atomic_write(target, "wb") as handle:
                torch.save(trainer.model.state_dict(), handle)


def describe_data(trainer: Trainer) -> str:
    """The header's training text: scans, sequences, epochs, batch and radii."""
    config, scans = trainer.config, trainer.train_set
    names = sorted({getattr(s, "name", "?") for s in scans.sequences})
    return (
        f"{len(scans)} scans from {len(names)} sequences ({', '.join(names[:8])}"
        f"{', ...' if len(names) > 8 else ''}); {config.epochs} epochs, batch {config.batch_size}, "
        f"positives {config.data.positive_radius_m} m, "
        f"non-negatives {config.data.non_negative_radius_m} m"
    )


def export_weights(
    state_path: str | Path,
    out: str | Path,
    config: TrainConfig | None = None,
    loop_threshold: bool = False,
    sequences: list | None = None,
) -> float | None:
    """Write the model of a training checkpoint (``last.pt``) as descriptor weights with their header; returns
    the header's loop threshold.

    For a run stopped before its last epoch, or an epoch other than the last chosen on the validation worlds;
    the header's training text records how many epochs it had. ``loop_threshold`` calibrates the threshold as
    ``final.pt``'s is (`calibrate_loop_threshold`), which builds the run's scan sets (from their cache when it is
    there, or from ``sequences``, as `Trainer` takes them); without it the header has none, and the loop
    detector then needs ``max_descriptor_distance``.
    """
    from loopclosure.models.checkpoint import read_torch_file, save_checkpoint
    from loopclosure.models.minkunext import MinkUNeXt

    state = read_torch_file(state_path, "cpu", "training checkpoint")
    try:
        config = config or TrainConfig.model_validate(state["config"])
        model = MinkUNeXt(config.model)
        model.load_state_dict(state["model"])
        header = config.descriptor_header(int(state["epoch"]))
    except (OSError, KeyError, RuntimeError, ValueError, TypeError) as err:
        raise WeightsError(f"not a training checkpoint of this trainer: {err!r}", path=state_path) from err
    threshold = None
    if loop_threshold:
        from loopclosure.training.trainer import Trainer

        no_resume = config.model_copy(update={"resume": False, "init_weights": None})  # the model is the state's
        threshold = calibrate_loop_threshold(Trainer(no_resume, model=model, sequences=sequences, quiet=True))
    save_checkpoint(
        out, model, config.preprocessing(shuffle=False), header["sensors"], header["training_data"], threshold
    )
    return threshold
