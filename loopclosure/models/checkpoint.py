"""Descriptor checkpoints: our self-describing files and the authors' MinkowskiEngine state_dicts.

Our format is a ``torch.save`` dict ``{"format": "loopclosure-descriptor", "format_version": 1,
"header": {...}, "state_dict": {...}}`` where the header names the architecture and its config, the
preprocessing config, the sensors the weights were trained for, the training data and the library version.
A training state of ``loopclosure train`` (``last.pt``) loads with the header its trainer stored beside the
model: the run's own model config, preprocessing and sensors. A bare ``state_dict`` (the authors'
``torch.save(model.state_dict())``, optionally with DataParallel's ``module.`` prefix or nested under ``"model"`` /
``"state_dict"``) loads too: its architecture is read off the kernel shapes and it is given the authors' own
preprocessing (``PreprocessConfig.authors()``, their KITTI / USyd ``.bin`` path), for unknown sensors.
Every failure (unreadable file, other architecture, wrong keys or shapes) is a WeightsError naming the file.

Files are read with ``torch.load(weights_only=True)`` (`read_torch_file`): tensors, dicts, lists, numbers and
strings only, so opening a stranger's file cannot run code. Nothing is allocated from what a header says: the
network is first built on torch's ``meta`` device and its shapes compared with the file's tensors, so a header
claiming a huge width is an error, not a 270 GB allocation. The header's fields are type-checked (the loop
threshold must be a positive finite number), and every weight must be a finite real number: a NaN or
infinite weight is an error naming the tensor, not NaN descriptors later.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from loopclosure import __version__
from loopclosure.models.minkunext import MinkUNeXt, MinkUNeXtConfig
from loopclosure.preprocess import PreprocessConfig
from odometry.base.errors import WeightsError
from odometry.base.files import atomic_write

FORMAT = "loopclosure-descriptor"
FORMAT_VERSION = 1
ARCHITECTURE = "minkunext"
MAX_LISTED = 6


@dataclass
class CheckpointHeader:
    """What a descriptor file says about itself.

    Attributes:
        architecture: network family (``"minkunext"``).
        model_config: ``MinkUNeXtConfig.to_dict()``.
        preprocess_config: ``PreprocessConfig.to_dict()`` the weights expect.
        sensors: sensor profile names the weights were trained on (empty: unknown, no warning).
        training_data: free text: datasets, protocol, epochs.
        loop_threshold: descriptor distance under which a loop candidate goes on to ICP verification, calibrated
            on the training run's validation matches (None: the loop detector's default).
        library_version: the version that wrote the file.
        authors_layout: True for a bare MinkowskiEngine state_dict (no header on disk).
    """

    architecture: str = ARCHITECTURE
    model_config: dict = field(default_factory=lambda: MinkUNeXtConfig().to_dict())
    preprocess_config: dict = field(default_factory=lambda: PreprocessConfig().to_dict())
    sensors: list[str] = field(default_factory=list)
    training_data: str = ""
    loop_threshold: float | None = None
    library_version: str = __version__
    authors_layout: bool = False

    @property
    def model(self) -> MinkUNeXtConfig:
        return MinkUNeXtConfig.from_dict(self.model_config)

    @property
    def preprocess(self) -> PreprocessConfig:
        return PreprocessConfig.from_dict(self.preprocess_config)


@dataclass
class Checkpoint:
    model: MinkUNeXt
    header: CheckpointHeader
    path: Path


def save_checkpoint(
    path: str | os.PathLike[str],
    model: MinkUNeXt,
    preprocess: PreprocessConfig | None = None,
    sensors: list[str] | tuple[str, ...] = (),
    training_data: str = "",
    loop_threshold: float | None = None,
) -> None:
    """Write ``model`` with a header, atomically (an interrupted save leaves the old file whole)."""
    header = CheckpointHeader(
        model_config=model.config.to_dict(),
        preprocess_config=(preprocess or PreprocessConfig()).to_dict(),
        sensors=[str(s) for s in sensors],
        training_data=training_data,
        loop_threshold=None if loop_threshold is None else float(loop_threshold),
    )
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "header": asdict(header),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
    }
    with atomic_write(path, "wb") as handle:
        torch.save(payload, handle)


def _numpy_array_globals() -> list:
    """What a pickled numpy uint32 array names (numpy 2): rebuilding one runs no code of the file's choosing."""
    from numpy._core.multiarray import _reconstruct

    return [_reconstruct, np.ndarray, np.dtype, type(np.dtype(np.uint32))]


def read_torch_file(
    path: str | os.PathLike[str],
    map_location: str | torch.device = "cpu",
    what: str = "checkpoint",
    numpy_arrays: bool = False,
):
    """``torch.load(path, weights_only=True)``: plain containers, numbers, strings and tensors only (a pickled
    object of any other type is refused, never built), every failure a `WeightsError` naming the file.
    ``numpy_arrays`` also admits numpy uint32 arrays (the RNG state of training checkpoints written before
    that state became plain numbers)."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"{what} file does not exist", path=path)
    try:
        with torch.serialization.safe_globals(_numpy_array_globals() if numpy_arrays else []):
            return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types for a damaged file (zip, pickle, EOF, runtime)
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        refused = next((line for line in lines if "GLOBAL" in line), None)
        if refused is not None:
            raise WeightsError(
                f"the {what} holds pickled objects other than tensors and plain data, which are never built "
                f"(they could run code): {refused}",
                path=path,
            ) from None
        # torch's text for a file that is no pickle at all: keep the line saying what it choked on.
        boilerplate = ("Weights only", "Please file", "Check the", "WeightsUnpickler error")
        detail = next((line for line in lines if not line.startswith(boilerplate)), "damaged file")
        raise WeightsError(f"cannot read the {what} ({type(exc).__name__}: {detail})", path=path) from None


def load_checkpoint(path: str | os.PathLike[str], device: str | torch.device = "cpu") -> Checkpoint:
    """Read either format, build the matching network and load the weights strictly, in eval mode."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError("weights file does not exist", path=path)
    payload = read_torch_file(path)
    if not isinstance(payload, dict):
        raise WeightsError(f"expected a dict of tensors, found {type(payload).__name__}", path=path)
    if payload.get("format") == FORMAT:
        header, state_dict = _read_ours(payload, path)
    elif is_training_state(payload):
        header, state_dict = _read_training_state(payload, path)
    else:
        state_dict = strip_prefix(_find_state_dict(payload, path))
        header = CheckpointHeader(
            model_config=infer_config(state_dict, path).to_dict(),
            preprocess_config=PreprocessConfig.authors().to_dict(),
            authors_layout=True,
        )
    check_weights(state_dict, path)
    try:
        with torch.device("meta"):  # shapes only: nothing of the header's size is allocated before they match
            shapes = MinkUNeXt(header.model, initialize=False)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise WeightsError(f"checkpoint header holds an invalid model config ({exc})", path=path) from None
    load_strict(shapes, state_dict, path, check_only=True)
    model = MinkUNeXt(header.model, initialize=False)
    load_strict(model, state_dict, path)
    return Checkpoint(model.to(device).eval(), header, path)


#: What every state of ``loopclosure train`` holds (`Trainer.state`): a file without one of them is not ours.
TRAINING_STATE_KEYS = frozenset({"epoch", "model", "optimizer", "sampler", "rng", "config"})


def is_training_state(payload: dict) -> bool:
    """A ``loopclosure train`` checkpoint (``last.pt``): the model beside the run's config and its own state."""
    return TRAINING_STATE_KEYS <= payload.keys() and isinstance(payload["model"], dict)


def _read_training_state(payload: dict, path: Path) -> tuple[CheckpointHeader, dict]:
    """The model of a training state with the header the trainer stored beside it (the run's model config,
    preprocessing and sensors). Read as a bare state_dict it would get the authors' preprocessing, and descriptors
    computed on other voxels than the network was trained on."""
    if "header" not in payload:
        raise WeightsError(
            "a training state without a descriptor header (written by an older trainer): export its weights with "
            "loopclosure.training.export.export_weights(STATE, OUT), which reads the run's config",
            path=path,
        )
    return _parsed(checked_header(payload["header"], path), path), _find_state_dict(payload, path)


def check_weights(state_dict: dict, path: Path) -> None:
    """Every weight a tensor of finite real numbers (integer buffers such as BatchNorm's step count allowed)."""
    for key, value in state_dict.items():
        if not isinstance(value, torch.Tensor):
            raise WeightsError(f"{key!r} is a {type(value).__name__}, not a tensor", path=path)
        if value.is_complex() or value.dtype == torch.bool:
            raise WeightsError(f"tensor {key!r} holds {value.dtype} values, expected real numbers", path=path)
        if value.is_floating_point() and not torch.isfinite(value).all():
            bad = int((~torch.isfinite(value)).sum())
            raise WeightsError(f"tensor {key!r} holds {bad} NaN or infinite values of {value.numel()}", path=path)


#: The type each `CheckpointHeader` field must have on disk, and how an error names it.
_HEADER_TYPES = {
    "architecture": (str, "a name"),
    "model_config": (dict, "a dict"),
    "preprocess_config": (dict, "a dict"),
    "sensors": (list, "a list of sensor names"),
    "training_data": (str, "a text"),
    "loop_threshold": ((int, float), "a positive number or null"),
    "library_version": (str, "a version text"),
    "authors_layout": (bool, "true or false"),
}


def _read_ours(payload: dict, path: Path) -> tuple[CheckpointHeader, dict]:
    version = payload.get("format_version", 0)
    if not isinstance(version, int) or isinstance(version, bool):
        raise WeightsError(f"checkpoint format_version {version!r} is not an integer", path=path)
    if version > FORMAT_VERSION:
        raise WeightsError(
            f"checkpoint format version {payload['format_version']} is newer than this library's "
            f"{FORMAT_VERSION}; upgrade loopclosure",
            path=path,
        )
    if not isinstance(payload.get("state_dict"), dict):
        raise WeightsError("checkpoint has no state_dict of tensors", path=path)
    header = checked_header(payload.get("header"), path)
    if header.architecture != ARCHITECTURE:
        raise WeightsError(
            f"checkpoint is for architecture {header.architecture!r}, this loader builds {ARCHITECTURE!r}",
            path=path,
        )
    return _parsed(header, path), payload["state_dict"]


def _parsed(header: CheckpointHeader, path: Path) -> CheckpointHeader:
    """``header`` once both its configs parse, so that a bad header fails here, naming the file."""
    try:
        MinkUNeXtConfig.from_dict(header.model_config)
        PreprocessConfig.from_dict(header.preprocess_config)
    except (TypeError, ValueError) as exc:
        raise WeightsError(f"checkpoint header holds an invalid config ({exc})", path=path) from exc
    return header


def checked_header(values, path: Path) -> CheckpointHeader:
    """The header of our format, every field of the type `CheckpointHeader` declares (a string where a number
    belongs fails here, naming the file and the field, not at the first keyframe of a run)."""
    if not isinstance(values, dict):
        raise WeightsError("checkpoint has no header dict", path=path)
    known = {f.name for f in fields(CheckpointHeader)}
    unknown = sorted(map(str, set(values) - known))
    if unknown:
        raise WeightsError(f"checkpoint header has unknown field(s) {unknown[:MAX_LISTED]}", path=path)
    for name, value in values.items():
        allowed, expected = _HEADER_TYPES[name]
        if value is None and name == "loop_threshold":
            continue
        if not isinstance(value, allowed) or (isinstance(value, bool) and allowed is not bool):
            raise WeightsError(f"checkpoint header {name} is {value!r}: expected {expected}", path=path)
    if not all(isinstance(s, str) for s in values.get("sensors", [])):
        raise WeightsError(f"checkpoint header sensors {values['sensors']!r}: expected sensor names", path=path)
    threshold = values.get("loop_threshold")
    if threshold is not None and not (math.isfinite(threshold) and threshold > 0):
        raise WeightsError(f"checkpoint header loop_threshold is {threshold!r}: expected a positive number", path=path)
    return CheckpointHeader(**values)


def _find_state_dict(payload: dict, path: Path) -> dict:
    if all(isinstance(v, torch.Tensor) for v in payload.values()):
        return payload
    for key in ("state_dict", "model_state_dict", "model"):
        nested = payload.get(key)
        if isinstance(nested, dict) and nested and all(isinstance(v, torch.Tensor) for v in nested.values()):
            return nested
    raise WeightsError(f"no state_dict found: top-level keys {sorted(map(str, payload))[:MAX_LISTED]}", path=path)


def strip_prefix(state_dict: dict, prefix: str = "module.") -> dict:
    """DataParallel / DistributedDataParallel saves prefix every key with ``module.``."""
    if state_dict and all(k.startswith(prefix) for k in state_dict):
        return {k[len(prefix) :]: v for k, v in state_dict.items()}
    return state_dict


def infer_config(state_dict: dict, path: Path) -> MinkUNeXtConfig:
    """Read in/out channels, widths and decoder depth of an authors' state_dict off its kernel shapes."""
    needed = ["conv0p1s1.kernel", "final.kernel"] + [f"block{k}.0.conv.kernel" for k in range(1, 5)]
    missing = [k for k in needed if k not in state_dict]
    if missing:
        found = sorted(state_dict)[:MAX_LISTED]
        raise WeightsError(
            f"not a MinkUNeXt state_dict: missing {missing[:MAX_LISTED]}; it holds keys like {found}", path=path
        )
    stem = state_dict["conv0p1s1.kernel"]
    stages = sum(f"block{k}.0.conv.kernel" in state_dict for k in (5, 6, 7))
    planes = list(MinkUNeXtConfig().planes)  # the widths of absent (not built) blocks do not matter
    for k in range(1, 9):
        if f"block{k}.0.conv.kernel" in state_dict:
            planes[k - 1] = int(state_dict[f"block{k}.0.conv.kernel"].shape[-1])
    try:
        return MinkUNeXtConfig(
            in_channels=int(stem.shape[-2]),
            out_channels=int(state_dict["final.kernel"].shape[-1]),
            init_dim=int(stem.shape[-1]),
            planes=tuple(planes),
            decoder_stages=max(stages, 1),
            keep_unused="block8.0.conv.kernel" in state_dict,
        )
    except ValueError as exc:
        raise WeightsError(f"cannot infer a MinkUNeXt architecture: {exc}", path=path) from exc


def load_strict(model: MinkUNeXt, state_dict: dict, path: Path, check_only: bool = False) -> None:
    """``load_state_dict(strict=True)`` with an error that lists the mismatching keys and shapes (only the
    check with ``check_only``, e.g. for a network built on the meta device)."""
    expected = model.state_dict()
    state_dict = dict(state_dict)
    for key, value in state_dict.items():
        # ME stores 1x1 stride-1 kernels 2-D; accept a (1, in, out) copy of one without user surgery.
        if key in expected and expected[key].dim() == 2 and value.dim() == 3 and value.shape[0] == 1:
            state_dict[key] = value[0]
    missing = sorted(set(expected) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(expected))
    shapes = [
        f"{k}: file {tuple(state_dict[k].shape)} vs model {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state_dict and tuple(state_dict[k].shape) != tuple(v.shape)
    ]
    kinds = [
        f"{k}: file {state_dict[k].dtype} vs model {v.dtype}"
        for k, v in expected.items()
        if k in state_dict and state_dict[k].is_floating_point() != v.is_floating_point()
    ]
    problems = []
    if kinds:
        problems.append(f"{len(kinds)} value types differ {kinds[:MAX_LISTED]}")
    if missing:
        problems.append(f"{len(missing)} missing keys {missing[:MAX_LISTED]}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected keys {unexpected[:MAX_LISTED]}")
    if shapes:
        problems.append(f"{len(shapes)} shape mismatches {shapes[:MAX_LISTED]}")
    if problems:
        raise WeightsError("weights do not fit the MinkUNeXt architecture: " + "; ".join(problems), path=path)
    if not check_only:
        model.load_state_dict(state_dict, strict=True)
