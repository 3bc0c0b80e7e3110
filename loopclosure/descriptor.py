"""Place descriptors behind one interface, chosen by name: ``load_descriptor("minkunext-si")`` or ``"scancontext"``.

A descriptor turns one scan (points in the sensor frame, intensity in the sensor's own scale) into a vector,
gives the key a nearest-neighbour index searches, and the distance used to accept a match (plus a yaw guess
where the descriptor knows one). MinkUNeXt-SI runs in inference mode and is deterministic: the same scan gives
the same vector, whatever the thread count.

Weights for another sensor: a checkpoint header lists the sensors it was trained on. Describing scans of a
sensor outside that list works (the sensor's own profile drives the preprocessing) but warns once with a
``SensorMismatchWarning``, since learned descriptors transfer poorly across sensors; Scan Context
(``load_descriptor("scancontext")``) is the training-free fallback.
"""

from __future__ import annotations

import os
import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from loopclosure.preprocess import PreprocessConfig, Voxels
from loopclosure.preprocess import preprocess as preprocess_scan
from loopclosure.scancontext import ScanContextConfig, ring_key, scan_context, scan_context_distance
from odometry.base.errors import ConfigError, LoopClosureError, WeightsError
from odometry.base.sensors import SensorProfile, get_sensor

DEFAULT_WEIGHTS = Path(__file__).parent / "weights" / "minkunext_si_default.pt"
CHECKPOINT_SUFFIXES = {".pt", ".pth", ".ckpt"}
Scan = tuple[np.ndarray, "np.ndarray | None"]


class SensorMismatchWarning(UserWarning):
    """Weights trained on other sensors are used on this one (see the module docstring)."""


class Descriptor(ABC):
    """What the loop detector needs from a place descriptor.

    Attributes:
        name: registry name (``"scancontext"``, ``"minkunext-si"``).
        dim: length of the descriptor vector; key_dim: length of its retrieval key.
        loop_threshold: the `distance` below which a retrieved keyframe goes on to ICP verification, the loop
            detector's default (``DetectorConfig.max_descriptor_distance`` overrides it). Its scale is the
            descriptor's own, hence it is declared here.
    """

    name: str
    dim: int
    key_dim: int
    loop_threshold: float

    @abstractmethod
    def describe(
        self, points: np.ndarray, intensity: np.ndarray | None = None, sensor: str | SensorProfile | None = None
    ) -> np.ndarray:
        """(N, 3) points [+ (N,) intensity] -> (dim,) float32."""

    def describe_many(self, scans: Sequence[Scan], sensor: str | SensorProfile | None = None) -> np.ndarray:
        """A list of (points, intensity) -> (B, dim) float32."""
        return np.stack([_in_batch(i, len(scans), self.describe, p, it, sensor) for i, (p, it) in enumerate(scans)])

    @abstractmethod
    def retrieval_key(self, desc: np.ndarray) -> np.ndarray:
        """(dim,) or (B, dim) -> (key_dim,) or (B, key_dim) float32: what a kNN index searches."""

    @abstractmethod
    def distance(self, query_desc: np.ndarray, candidate_desc: np.ndarray) -> tuple[float, float | None]:
        """(distance to threshold, yaw of T_candidate_query in radians or None)."""


def _in_batch(index: int, size: int, function: Callable, *args):
    """Name the scan's position in a batch of several when its input is rejected."""
    try:
        return function(*args)
    except LoopClosureError as exc:
        if size == 1:
            raise
        raise type(exc)(f"scan {index} of the batch: {exc.reason}", path=exc.path, frame=exc.frame) from exc


#: The loop threshold of weights that carry none (an authors' state_dict, an untrained network). The output is
#: not normalised and its scale depends on the weights, so set ``detector.max_descriptor_distance`` for them.
UNCALIBRATED_LOOP_THRESHOLD = 1.0


class MinkUNeXtDescriptor(Descriptor):
    """MinkUNeXt(-SI): preprocessing + network; Euclidean distance on the unnormalised output (``out_channels``
    long: 512 for the authors' network, 256 for the shipped compact weights)."""

    def __init__(
        self,
        model,
        preprocess: PreprocessConfig | None = None,
        sensor: str | SensorProfile | None = None,
        trained_sensors: Sequence[str] = (),
        device: str = "cpu",
        name: str = "minkunext-si",
        loop_threshold: float | None = None,
    ):
        self.model = model.to(device).eval()
        # The scale of the unnormalised output depends on the weights, so the threshold comes with them (the
        # checkpoint header's, calibrated in training).
        self.loop_threshold = UNCALIBRATED_LOOP_THRESHOLD if loop_threshold is None else float(loop_threshold)
        self.preprocess = preprocess or PreprocessConfig()
        self.sensor = None if sensor is None else get_sensor(sensor)
        self.trained_sensors = tuple(get_sensor(s).name for s in trained_sensors)
        self.device = device
        self.name = name
        self.dim = model.config.out_channels
        self.key_dim = self.dim
        self._warned: set[str] = set()

    def resolve_sensor(self, sensor: str | SensorProfile | None) -> SensorProfile:
        """The call's sensor, else the descriptor's, else the first trained one, else the generic profile."""
        if sensor is None:
            sensor = self.sensor or (self.trained_sensors[0] if self.trained_sensors else "generic")
        profile = get_sensor(sensor)
        if self.trained_sensors and profile.name not in self.trained_sensors and profile.name not in self._warned:
            self._warned.add(profile.name)
            warnings.warn(
                f"{self.name} weights were trained on {list(self.trained_sensors)}, not on {profile.name!r}: "
                "expect poorer retrieval; load_descriptor('scancontext') is the training-free fallback",
                SensorMismatchWarning,
                stacklevel=3,
            )
        return profile

    def voxelize(self, scans: Sequence[Scan], sensor: str | SensorProfile | None = None) -> list[Voxels]:
        profile = self.resolve_sensor(sensor)
        return [
            _in_batch(i, len(scans), preprocess_scan, p, it, profile, self.preprocess)
            for i, (p, it) in enumerate(scans)
        ]

    def embed(self, voxels: list[Voxels]) -> np.ndarray:
        """One forward pass over the voxels of several scans -> (B, dim) float32."""
        import torch

        from loopclosure import sparse as ME

        with ME.engine_threads(), torch.inference_mode():  # every op of the pass single-threaded but the engine's
            coordinates = ME.batched_coordinates([v.coordinates for v in voxels])
            features = torch.from_numpy(np.concatenate([v.features for v in voxels]))
            x = ME.SparseTensor(features.to(self.device), coordinates.to(self.device))
            return self.model(x).float().cpu().numpy()

    def describe(self, points, intensity=None, sensor=None) -> np.ndarray:
        return self.describe_many([(points, intensity)], sensor)[0]

    def describe_many(self, scans, sensor=None) -> np.ndarray:
        if len(scans) == 0:
            return np.zeros((0, self.dim), dtype=np.float32)
        return self.embed(self.voxelize(scans, sensor))

    def retrieval_key(self, desc: np.ndarray) -> np.ndarray:
        return np.asarray(desc, dtype=np.float32)

    def distance(self, query_desc, candidate_desc) -> tuple[float, None]:
        diff = np.asarray(query_desc, np.float64) - np.asarray(candidate_desc, np.float64)
        return float(np.linalg.norm(diff)), None


class ScanContextDescriptor(Descriptor):
    """Scan Context: a flattened (rings x sectors) max-height image, ring-key retrieval, yaw from the best shift.

    The sensor argument is accepted for the common interface and unused: Scan Context needs only geometry.
    """

    name = "scancontext"
    # The cosine distance lies in [0, 1]; the paper accepts below about 0.2-0.4. ICP verification follows, so a
    # loose pre-filter costs only time.
    loop_threshold = 0.4

    def __init__(self, config: ScanContextConfig | None = None):
        self.config = config or ScanContextConfig()
        self.dim = self.config.rings * self.config.sectors
        self.key_dim = self.config.rings

    def describe(self, points, intensity=None, sensor=None) -> np.ndarray:
        return scan_context(points, self.config).reshape(-1)

    def _image(self, desc: np.ndarray) -> np.ndarray:
        desc = np.asarray(desc, dtype=np.float32)
        return desc.reshape(*desc.shape[:-1], self.config.rings, self.config.sectors)

    def retrieval_key(self, desc: np.ndarray) -> np.ndarray:
        return ring_key(self._image(desc), self.config.ring_key)

    def distance(self, query_desc, candidate_desc) -> tuple[float, float]:
        return scan_context_distance(self._image(query_desc), self._image(candidate_desc), self.config)


_DEFAULT = object()


def load_minkunext_si(
    device: str = "cpu",
    sensor: str | SensorProfile | None = None,
    weights: str | os.PathLike[str] | None | object = _DEFAULT,
    random_init: bool = False,
    seed: int = 0,
    model_config=None,
    preprocess: PreprocessConfig | None = None,
) -> MinkUNeXtDescriptor:
    """MinkUNeXt-SI from a checkpoint (default: the shipped weights) or, with ``random_init``, untrained.

    Args:
        weights: checkpoint path (ours or an authors' MinkowskiEngine state_dict); default
            ``loopclosure/weights/minkunext_si_default.pt``.
        random_init: build an untrained network with the authors' initialisation (tests, benchmarks);
            requires ``weights=None`` or leaving it out.
        seed: initialisation seed for ``random_init``.
        model_config: ``MinkUNeXtConfig`` for ``random_init`` (e.g. ``MinkUNeXtConfig.compact()``).
        preprocess: ``PreprocessConfig`` overriding the checkpoint's (an authors' file cannot say whether it
            was trained on the S or the SI input; SI is assumed).
    """
    from loopclosure.models.checkpoint import CheckpointHeader, load_checkpoint
    from loopclosure.models.minkunext import MinkUNeXt, MinkUNeXtConfig

    if random_init:
        if weights is not _DEFAULT and weights is not None:
            raise ConfigError("pass either weights=PATH or random_init=True, not both")
        model = MinkUNeXt(model_config or MinkUNeXtConfig(), seed=seed)
        header = CheckpointHeader(model_config=model.config.to_dict(), training_data="untrained (random init)")
    else:
        if model_config is not None:
            raise ConfigError("model_config applies to random_init only; a checkpoint carries its architecture")
        if weights is None:
            raise WeightsError("weights=None: pass weights=PATH to a checkpoint, or random_init=True for tests")
        path = DEFAULT_WEIGHTS if weights is _DEFAULT else Path(weights)
        if weights is _DEFAULT and not path.is_file():
            raise WeightsError(
                "no default MinkUNeXt-SI weights are installed; pass weights=PATH to a checkpoint (ours or an "
                "authors' MinkowskiEngine .pth), use random_init=True for an untrained network, or use "
                "load_descriptor('scancontext')",
                path=path,
            )
        checkpoint = load_checkpoint(path, device)
        model, header = checkpoint.model, checkpoint.header
    return MinkUNeXtDescriptor(
        model, preprocess or header.preprocess, sensor, header.sensors, device, loop_threshold=header.loop_threshold
    )


def load_scancontext(
    device: str = "cpu", sensor: str | SensorProfile | None = None, config: ScanContextConfig | None = None, **fields
) -> ScanContextDescriptor:
    """Scan Context; ``fields`` override ``ScanContextConfig`` defaults (e.g. ``lidar_height=1.73``)."""
    if config is not None and fields:
        raise ConfigError("pass either config or individual Scan Context fields, not both")
    try:
        return ScanContextDescriptor(config or ScanContextConfig(**fields))
    except ValidationError as exc:
        raise ConfigError(f"invalid Scan Context option: {exc}") from None


#: The descriptors by name, the library's one list of them (Scan Context, the training-free default, first).
DESCRIPTORS: dict[str, Callable[..., Descriptor]] = {
    "scancontext": load_scancontext,
    "minkunext-si": load_minkunext_si,
}


def load_descriptor(
    name_or_path: str | os.PathLike[str], device: str = "cpu", sensor: str | SensorProfile | None = None, **kw
) -> Descriptor:
    """A registered descriptor by name (keyword options go to its loader) or a MinkUNeXt checkpoint path."""
    key = str(name_or_path)
    if key.lower() in DESCRIPTORS:
        return DESCRIPTORS[key.lower()](device=device, sensor=sensor, **kw)
    path = Path(name_or_path)
    if path.suffix.lower() in CHECKPOINT_SUFFIXES or path.exists():
        return load_minkunext_si(device=device, sensor=sensor, weights=path, **kw)
    raise ConfigError(
        f"unknown descriptor {key!r}: use one of {sorted(DESCRIPTORS)} or a checkpoint path "
        f"({', '.join(sorted(CHECKPOINT_SUFFIXES))})"
    )
