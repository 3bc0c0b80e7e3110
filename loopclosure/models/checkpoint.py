"""Descriptor checkpoints: our self-describing files and the authors' MinkowskiEngine state_dicts.

Our format is a ``torch.save`` dict ``{"format": "loopclosure-descriptor", "format_version": 1,
"header": {...}, "state_dict": {...}}`` where the header names the architecture and its config, the
preprocessing config, the sensors the weights were trained for, the training data and the library version.
A bare ``state_dict`` (the authors' ``torch.save(model.state_dict())``, optionally with DataParallel's
``module.`` prefix or nested under ``"model"`` / ``"state_dict"``) loads too: its architecture is read off the
kernel shapes and it is given the authors' own preprocessing (``PreprocessConfig.authors()``, their KITTI / USyd
``.bin`` path), for unknown sensors.
Every failure (unreadable file, other architecture, wrong keys or shapes) is a WeightsError naming the file.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from loopclosure import __version__
from loopclosure.errors import WeightsError
from loopclosure.geometry import atomic_write
from loopclosure.models.minkunext import MinkUNeXt, MinkUNeXtConfig
from loopclosure.preprocess import PreprocessConfig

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


def load_checkpoint(path: str | os.PathLike[str], device: str | torch.device = "cpu") -> Checkpoint:
    """Read either format, build the matching network and load the weights strictly, in eval mode."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError("weights file does not exist", path=path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a damaged file (zip, pickle, EOF, runtime)
        raise WeightsError(f"cannot read the checkpoint ({type(exc).__name__}: {exc})", path=path) from exc
    if not isinstance(payload, dict):
        raise WeightsError(f"expected a dict of tensors, found {type(payload).__name__}", path=path)
    if payload.get("format") == FORMAT:
        header, state_dict = _read_ours(payload, path)
    else:
        state_dict = strip_prefix(_find_state_dict(payload, path))
        header = CheckpointHeader(
            model_config=infer_config(state_dict, path).to_dict(),
            preprocess_config=PreprocessConfig.authors().to_dict(),
            authors_layout=True,
        )
    model = MinkUNeXt(header.model, initialize=False)
    load_strict(model, state_dict, path)
    return Checkpoint(model.to(device).eval(), header, path)


def _read_ours(payload: dict, path: Path) -> tuple[CheckpointHeader, dict]:
    if payload.get("format_version", 0) > FORMAT_VERSION:
        raise WeightsError(
            f"checkpoint format version {payload['format_version']} is newer than this library's "
            f"{FORMAT_VERSION}; upgrade loopclosure",
            path=path,
        )
    try:
        header = CheckpointHeader(**payload["header"])
    except (KeyError, TypeError) as exc:
        raise WeightsError(f"malformed checkpoint header ({exc})", path=path) from exc
    if header.architecture != ARCHITECTURE:
        raise WeightsError(
            f"checkpoint is for architecture {header.architecture!r}, this loader builds {ARCHITECTURE!r}",
            path=path,
        )
    try:  # parse both configs now so that a bad header fails here, naming the file
        MinkUNeXtConfig.from_dict(header.model_config)
        PreprocessConfig.from_dict(header.preprocess_config)
    except (TypeError, ValueError) as exc:
        raise WeightsError(f"checkpoint header holds an invalid config ({exc})", path=path) from exc
    return header, payload["state_dict"]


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


def load_strict(model: MinkUNeXt, state_dict: dict, path: Path) -> None:
    """``load_state_dict(strict=True)`` with an error that lists the mismatching keys and shapes."""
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
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing keys {missing[:MAX_LISTED]}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected keys {unexpected[:MAX_LISTED]}")
    if shapes:
        problems.append(f"{len(shapes)} shape mismatches {shapes[:MAX_LISTED]}")
    if problems:
        raise WeightsError("weights do not fit the MinkUNeXt architecture: " + "; ".join(problems), path=path)
    model.load_state_dict(state_dict, strict=True)
