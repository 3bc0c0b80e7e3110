"""Training augmentations of MinkUNeXt-SI (spec C.5, aug_mode 1), seeded.

Per element: jitter, random point removal, random translation, random block removal. Per batch (one draw
shared by all clouds of the batch): a small rotation about z and a flip of the first or second axis.

``space="cartesian"`` (the default) applies them to x, y, z before the spherical conversion, as MinkLoc3D-SI
does: a rotation is a rotation, a flip is a mirror, and removed points are really removed. ``space=
"spherical"`` reproduces the authors' order (spec B.6, G.10): the same operations on the (r, theta, phi)
rows after the conversion, where the "rotation" mixes r and theta, a flip negates r or theta, the block is
an r-theta rectangle and removed points are moved to the origin (they form one voxel there).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from odometry.base.config import YamlConfig
from odometry.base.errors import ConfigError


class AugmentConfig(YamlConfig):
    """Parameters of the augmentations; the defaults are the authors' values (C.5)."""

    kind = "augmentation config"

    enabled: bool = True
    space: Literal["cartesian", "spherical"] = Field("cartesian", description="where the transforms apply")
    jitter_sigma: float = Field(0.001, description="std of the Gaussian noise added to every coordinate")
    jitter_clip: float = Field(0.002, description="the noise is clipped to +-this")
    remove_max_ratio: float = Field(0.1, description="a U(0, this) share of the points is removed")
    translation_delta: float = Field(0.01, description="one shift per cloud, this * N(0, 1) per axis")
    block_p: float = Field(0.4, description="probability of erasing one rectangle of the first two axes")
    block_scale: tuple[float, float] = Field((0.02, 0.33), description="rectangle area / bounding-box area")
    block_ratio: tuple[float, float] = Field((0.3, 3.3), description="rectangle aspect ratio range")
    rotation_max_deg: float = Field(5.0, description="batch rotation about z, uniform in +-this")
    element_yaw_deg: float = Field(
        0.0,
        description="per cloud, a rotation about the sensor's z axis uniform in +-this (cartesian only; 0: none, "
        "the authors'): pairs then differ in heading as revisits in the other direction do",
    )
    element_shift_m: float = Field(
        0.0,
        description="per cloud, a horizontal shift of this * N(0, 1) per axis, metres (cartesian only; 0: none): "
        "the sensor off the lane it drove, as a revisit from another lane is",
    )
    flip_p: tuple[float, float] = Field((0.25, 0.25), description="probabilities of negating axis 0 / axis 1")


class Augmenter:
    """Applies `AugmentConfig` to (coordinates (N, 3), features (N,)) pairs with a caller's Generator."""

    def __init__(self, config: AugmentConfig | None = None) -> None:
        self.config = config or AugmentConfig()
        if self.config.space == "spherical" and (self.config.element_yaw_deg or self.config.element_shift_m):
            raise ConfigError("element_yaw_deg and element_shift_m move the sensor: they need space='cartesian'")

    def element(
        self, coords: np.ndarray, features: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per-element transforms: jitter, point removal, translation, block removal."""
        cfg = self.config
        coords = coords + np.clip(rng.normal(0.0, cfg.jitter_sigma, coords.shape), -cfg.jitter_clip, cfg.jitter_clip)
        removed = np.zeros(len(coords), dtype=bool)
        n_remove = int(len(coords) * rng.uniform(0.0, cfg.remove_max_ratio))
        removed[rng.choice(len(coords), size=n_remove, replace=False)] = True
        coords = coords + cfg.translation_delta * rng.standard_normal(3)
        if rng.uniform() < cfg.block_p:
            removed |= self._block(coords, rng)
        if cfg.element_yaw_deg:  # drawn only when asked for, so the authors' draws stay as they were
            angle = np.radians(cfg.element_yaw_deg) * rng.uniform(-1.0, 1.0)
            c, s = np.cos(angle), np.sin(angle)
            coords = coords @ np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        if cfg.element_shift_m:
            coords = coords + np.append(cfg.element_shift_m * rng.standard_normal(2), 0.0)
        return self._drop(coords, features, removed)

    def _block(self, coords: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        # torchvision RandomErasing's rectangle sampling, on the bounding box of the first two axes.
        cfg = self.config
        lo, hi = coords[:, :2].min(axis=0), coords[:, :2].max(axis=0)
        size = hi - lo
        for _ in range(10):
            area = size[0] * size[1] * rng.uniform(*cfg.block_scale)
            ratio = np.exp(rng.uniform(np.log(cfg.block_ratio[0]), np.log(cfg.block_ratio[1])))
            w, h = np.sqrt(area * ratio), np.sqrt(area / ratio)
            if w < size[0] and h < size[1]:
                x0, y0 = lo[0] + rng.uniform(0, size[0] - w), lo[1] + rng.uniform(0, size[1] - h)
                inside = (coords[:, 0] >= x0) & (coords[:, 0] < x0 + w)
                return inside & (coords[:, 1] >= y0) & (coords[:, 1] < y0 + h)
        return np.zeros(len(coords), dtype=bool)

    def _drop(self, coords: np.ndarray, features: np.ndarray, removed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.config.space == "cartesian" or not removed.any():
            return coords[~removed], features[~removed]
        coords = coords.copy()
        coords[removed] = 0.0  # the authors zero removed rows; they all land in the origin voxel
        return coords, features

    def batch_transform(self, rng: np.random.Generator) -> np.ndarray:
        """One (3, 3) matrix for the whole batch: z rotation then flip; apply as ``coords @ M``."""
        cfg = self.config
        angle = np.radians(cfg.rotation_max_deg) * 2.0 * (rng.uniform() - 0.5)
        c, s = np.cos(angle), np.sin(angle)
        rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        flip = np.ones(3)
        draw = rng.uniform()
        if draw < cfg.flip_p[0]:
            flip[0] = -1.0
        elif draw < cfg.flip_p[0] + cfg.flip_p[1]:
            flip[1] = -1.0
        return rotation @ np.diag(flip)
