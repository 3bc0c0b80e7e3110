"""Loop candidates: kNN retrieval over the keyframe index, re-ranked by the descriptor's own distance.

For a query keyframe: the ``top_k`` nearest retrieval keys among keyframes outside the exclusion window
(recent in time or in travelled distance), re-ranked by ``Descriptor.distance`` (which for Scan Context also
estimates the yaw), kept when the distance is below the threshold and, optionally, when the candidate lies
where the current trajectory estimate allows it to be (the spatial gate).

Spatial gates (``gate``):

- ``"none"``: descriptors alone decide.
- ``"drift"``: accept a candidate whose estimated distance to the query is below
  ``gate_radius_m + gate_drift_per_m * (travelled between them)``: odometry drift grows with travel.
- ``"covariance"``: accept when the squared Mahalanobis distance of the estimated position difference under
  the pose graph's marginal position covariances (query plus candidate, plus ``gate_radius_m`` squared
  isotropic) is below ``gate_chi2`` (3 degrees of freedom).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field

from loopclosure.index import DescriptorIndex, Exclusion
from loopclosure.types import Keyframe
from odometry.base.config import YamlConfig
from odometry.base.errors import ConfigError


class DetectorConfig(YamlConfig):
    """Loop candidate selection."""

    kind = "detector config"

    top_k: int = Field(10, ge=1, description="neighbours retrieved from the index before re-ranking")
    max_candidates: int = Field(3, ge=1, description="candidates passed to ICP verification per keyframe")
    max_descriptor_distance: float | None = Field(
        None,
        gt=0,
        description="re-ranked descriptor distance above which a candidate is dropped; None: the descriptor's own "
        "loop_threshold (Scan Context 0.4; MinkUNeXt-SI: the value calibrated with its weights)",
    )
    exclude_recent_s: float = Field(
        20.0, ge=0, description="keyframes fewer than this many seconds before the query are never candidates"
    )
    exclude_recent_m: float = Field(
        30.0, ge=0, description="keyframes fewer than this many travelled metres before the query are never candidates"
    )
    metric: Literal["l2", "cosine"] = Field("l2", description="distance between retrieval keys in the index")
    backend: Literal["exact", "faiss"] = Field("exact", description="exact numpy search or faiss (large maps)")
    gate: Literal["none", "drift", "covariance"] = Field("drift", description="spatial gate, see module docstring")
    gate_radius_m: float = Field(10.0, ge=0, description="gate radius at zero travel (metres)")
    gate_drift_per_m: float = Field(0.1, ge=0, description="gate radius growth per travelled metre (drift)")
    gate_chi2: float = Field(16.27, gt=0, description="covariance gate bound (chi2, 3 dof, 0.999 by default)")


@dataclass(frozen=True)
class Candidate:
    """A keyframe that may be a revisit of the query."""

    match_id: int
    descriptor_distance: float
    yaw: float | None
    key_distance: float


# keyframe id -> (3, 3) marginal covariance of its position in the world frame (the covariance gate)
CovarianceFn = Callable[[int], np.ndarray]


class LoopDetector:
    """Holds the index and the descriptors of the keyframes added so far."""

    def __init__(self, descriptor, config: DetectorConfig | None = None):
        self.descriptor = descriptor
        self.config = config or DetectorConfig()
        if self.config.max_descriptor_distance is None and getattr(descriptor, "loop_threshold", None) is None:
            raise ConfigError(
                f"descriptor {descriptor.name!r} declares no loop_threshold: set detector.max_descriptor_distance"
            )
        self.index = DescriptorIndex(descriptor.key_dim, self.config.metric, self.config.backend)
        self._descriptors: dict[int, np.ndarray] = {}
        self._travelled: dict[int, float] = {}

    @property
    def threshold(self) -> float:
        """The config's ``max_descriptor_distance`` when set, else the descriptor's ``loop_threshold``."""
        if self.config.max_descriptor_distance is not None:
            return self.config.max_descriptor_distance
        return float(self.descriptor.loop_threshold)

    def add(self, keyframe: Keyframe) -> None:
        """Make a described keyframe searchable (undescribed ones are skipped)."""
        if keyframe.descriptor is None:
            return
        key = self.descriptor.retrieval_key(keyframe.descriptor)
        self.index.add(keyframe.id, key, keyframe.stamp, keyframe.travelled)
        self._descriptors[keyframe.id] = keyframe.descriptor
        self._travelled[keyframe.id] = keyframe.travelled

    def rank(self, descriptor: np.ndarray, exclusion: Exclusion | None = None) -> list[Candidate]:
        """Top-k by retrieval key, re-ranked by descriptor distance and thresholded (no spatial gate)."""
        key = self.descriptor.retrieval_key(descriptor)
        ids, key_dist = self.index.search(key, self.config.top_k, exclusion)
        threshold = self.threshold
        ranked = []
        for match_id, kd in zip(ids.tolist(), key_dist.tolist(), strict=True):
            dist, yaw = self.descriptor.distance(descriptor, self._descriptors[match_id])
            if dist <= threshold:
                ranked.append(Candidate(match_id, float(dist), None if yaw is None else float(yaw), float(kd)))
        ranked.sort(key=lambda c: (c.descriptor_distance, c.match_id))
        return ranked

    def candidates(
        self,
        query: Keyframe,
        positions: Mapping[int, np.ndarray] | None = None,
        covariance: CovarianceFn | None = None,
    ) -> list[Candidate]:
        """Candidates for ``query`` (not itself in the index yet), best first, at most ``max_candidates``.

        ``positions`` maps keyframe ids (the query's included) to their current estimated positions (3,); the
        spatial gate needs them, and ``covariance`` (id -> 3x3 world position covariance) for ``gate="covariance"``.
        """
        if query.descriptor is None:
            return []
        exclusion = Exclusion(
            stamp=query.stamp,
            travelled=query.travelled,
            window_s=self.config.exclude_recent_s,
            window_m=self.config.exclude_recent_m,
        )
        ranked = self.rank(query.descriptor, exclusion)
        if self.config.gate != "none" and positions is not None:
            ranked = [c for c in ranked if self._inside_gate(query, c.match_id, positions, covariance)]
        return ranked[: self.config.max_candidates]

    def _inside_gate(
        self, query: Keyframe, match_id: int, positions: Mapping[int, np.ndarray], covariance: CovarianceFn | None
    ) -> bool:
        delta = np.asarray(positions[query.id]) - np.asarray(positions[match_id])
        cfg = self.config
        if cfg.gate == "covariance" and covariance is not None:
            cov = covariance(query.id) + covariance(match_id) + cfg.gate_radius_m**2 * np.eye(3)
            return float(delta @ np.linalg.solve(cov, delta)) <= cfg.gate_chi2
        travelled = abs(query.travelled - self._travelled[match_id])
        return float(np.linalg.norm(delta)) <= cfg.gate_radius_m + cfg.gate_drift_per_m * travelled
