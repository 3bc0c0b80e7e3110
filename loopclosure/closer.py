"""``LoopCloser``: the plug-in loop closer for any odometry (it never imports ``odometry``).

Feed it keyframes (scan, intensity, odometry pose ``T_world_sensor``); for each it describes the scan, asks the
detector for candidates among earlier keyframes, verifies them with GICP, adds the verified loops to the
GTSAM pose graph and returns the loops it accepted. ``optimized_poses()`` gives the corrected keyframe poses.

A saved map (``save``/``load``) relocalises new scans (``localize``) and can take in a second session
(``merge``): its keyframes are matched against the map, the strongest inter-session loop anchors the second
graph in the first's world frame, and the joint graph is optimised.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass

import numpy as np
from pydantic import Field, ValidationError

from loopclosure.config import YamlConfig
from loopclosure.detector import DetectorConfig, LoopDetector
from loopclosure.errors import ConfigError, DataError, EmptyScanError, MapFileError, NonFiniteError
from loopclosure.geometry import invert
from loopclosure.mapstore import load_map, save_map
from loopclosure.posegraph import PoseGraph, PoseGraphConfig, checked_pose
from loopclosure.types import Keyframe, LoopConstraint
from loopclosure.verifier import PreparedCloud, Verifier, VerifierConfig


class LoopCloserConfig(YamlConfig):
    """Everything the loop closer does, one nested config (YAML: ``from_yaml`` / ``to_yaml``)."""

    kind = "loop-closer config"

    detector: DetectorConfig = Field(default_factory=DetectorConfig, description="loop candidate selection")
    verifier: VerifierConfig = Field(default_factory=VerifierConfig, description="ICP verification")
    posegraph: PoseGraphConfig = Field(default_factory=PoseGraphConfig, description="pose graph optimisation")
    max_loops_per_keyframe: int = Field(1, ge=1, description="stop verifying a keyframe's candidates after this many")
    use_odometry_guess: bool = Field(
        True, description="also start ICP from the relative pose of the current estimates (useful at low drift)"
    )
    keep_scans: bool = Field(False, description="keep each keyframe's full scan (memory) besides its ICP cloud")
    localization_candidates: int = Field(5, ge=1, description="map keyframes ICP tries when relocalising a scan")


@dataclass
class LocalizationResult:
    """Where a scan lies in a map.

    Attributes:
        pose: (4, 4) ``T_map_sensor`` of the scan.
        match_id: the map keyframe it was registered to.
        relative_pose: (4, 4) ``T_match_scan``.
        fitness: point-to-plane RMSE (m) of the inliers (lower is better).
        inlier_ratio: share of the scan's downsampled points close to the match cloud.
        descriptor_distance: descriptor distance to the match.
    """

    pose: np.ndarray
    match_id: int
    relative_pose: np.ndarray
    fitness: float
    inlier_ratio: float
    descriptor_distance: float


class LoopCloser:
    """Loop closure for keyframes from any odometry; see the module docstring.

    Args:
        descriptor: a ``Descriptor`` or a name/checkpoint path for ``loopclosure.descriptor.load_descriptor``.
        config: the loop-closer config (defaults documented on ``LoopCloserConfig``).
        sensor: sensor name or ``SensorProfile`` passed to the descriptor.
    """

    def __init__(self, descriptor="scancontext", config: LoopCloserConfig | None = None, sensor=None):
        if isinstance(descriptor, str | os.PathLike):
            from loopclosure.descriptor import load_descriptor

            descriptor = load_descriptor(descriptor, sensor=sensor)
        self.descriptor = descriptor
        self.config = config or LoopCloserConfig()
        if self.config.detector.gate == "covariance" and self.config.posegraph.optimizer == "gnc":
            raise ConfigError("the covariance gate needs iSAM2 marginals: use optimizer 'isam2' or another gate")
        self.sensor = sensor
        self.detector = LoopDetector(descriptor, self.config.detector)
        self.verifier = Verifier(self.config.verifier)
        self.graph = PoseGraph(self.config.posegraph)
        self.keyframes: dict[int, Keyframe] = {}
        self.constraints: list[LoopConstraint] = []
        self._session = 0
        self._last: Keyframe | None = None  # the odometry chain continues from here

    # ----------------------------------------------------------------- the plug-in API
    def add_keyframe(
        self,
        id: int,
        points: np.ndarray,
        intensity: np.ndarray | None,
        pose: np.ndarray,
        stamp: float | None = None,
        frame_index: int | None = None,
    ) -> list[LoopConstraint]:
        """Add a keyframe (``pose`` = odometry ``T_world_sensor``); returns the loops accepted for it."""
        id = int(id)
        if id in self.keyframes:
            raise DataError(f"keyframe {id} was already added", frame=id)
        points, intensity = _checked_scan(points, intensity, id)
        pose = checked_pose(pose, id)
        previous = self._last
        travelled = (
            0.0 if previous is None else previous.travelled + float(np.linalg.norm(pose[:3, 3] - previous.pose[:3, 3]))
        )
        stamp = float("nan") if stamp is None else float(stamp)
        cloud_ds = self.verifier.voxelize(points)
        keyframe = Keyframe(
            id=id,
            frame_index=id if frame_index is None else int(frame_index),
            stamp=stamp,
            pose=pose,
            points=points if self.config.keep_scans else None,
            intensity=intensity if self.config.keep_scans else None,
            cloud_ds=cloud_ds,
            descriptor=self._describe_or_none(points, intensity, id),
            travelled=travelled,
            session=self._session,
        )
        self.graph.add_keyframe(id, pose, stamp)
        self.verifier.add(id, cloud_ds)
        self.keyframes[id] = keyframe
        self._last = keyframe
        accepted = self._close_loops(keyframe)
        self.detector.add(keyframe)
        return accepted

    def optimized_poses(self) -> dict[int, np.ndarray]:
        return self.graph.poses()

    def describe(self, points: np.ndarray, intensity: np.ndarray | None = None) -> np.ndarray:
        """The descriptor of one scan (no keyframe is added)."""
        return self.descriptor.describe(points, intensity, sensor=self.sensor)

    def localize(self, points: np.ndarray, intensity: np.ndarray | None = None) -> LocalizationResult | None:
        """Register a scan against the map: the pose in the map frame, or None when no candidate verifies."""
        points, intensity = _checked_scan(points, intensity, None)
        descriptor = self._describe_or_none(points, intensity, None)
        if descriptor is None:
            return None
        return self._localize(self.verifier.downsample(points), descriptor)

    # ----------------------------------------------------------------- maps
    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the map (keyframes, descriptors, ICP clouds, constraints, poses, config) to one file."""
        ids = sorted(self.keyframes)
        kfs = [self.keyframes[i] for i in ids]
        optimised = self.optimized_poses()
        described = np.array([k.descriptor is not None for k in kfs], dtype=bool)
        descriptors = np.zeros((len(kfs), self.descriptor.dim), dtype=np.float32)
        for row, k in enumerate(kfs):
            if k.descriptor is not None:
                descriptors[row] = k.descriptor
        clouds = [k.cloud_ds.astype(np.float32) for k in kfs]
        cons = self.constraints
        arrays = {
            "ids": np.array(ids, dtype=np.int64),
            "frame_index": np.array([k.frame_index for k in kfs], dtype=np.int64),
            "stamps": np.array([k.stamp for k in kfs], dtype=np.float64),
            "travelled": np.array([k.travelled for k in kfs], dtype=np.float64),
            "sessions": np.array([k.session for k in kfs], dtype=np.int64),
            "odometry_poses": np.array([k.pose for k in kfs], dtype=np.float64).reshape(-1, 4, 4),
            "optimized_poses": np.array([optimised[i] for i in ids], dtype=np.float64).reshape(-1, 4, 4),
            "described": described,
            "descriptors": descriptors,
            "cloud_points": np.concatenate(clouds) if clouds else np.zeros((0, 3), dtype=np.float32),
            "cloud_offsets": np.cumsum([0] + [len(c) for c in clouds]).astype(np.int64),
            "loop_ids": np.array([[c.query_id, c.match_id, c.num_inliers] for c in cons], dtype=np.int64).reshape(
                -1, 3
            ),
            "loop_poses": np.array([c.relative_pose for c in cons], dtype=np.float64).reshape(-1, 4, 4),
            "loop_information": np.array([c.information for c in cons], dtype=np.float64).reshape(-1, 6, 6),
            "loop_scores": np.array(
                [[c.descriptor_distance, c.fitness, c.inlier_ratio, c.yaw_init] for c in cons], dtype=np.float64
            ).reshape(-1, 4),
            "loop_accepted": np.array([c.accepted for c in cons], dtype=bool),
            "loop_reasons": np.array(json.dumps([c.reason for c in cons])),
            "config": np.array(self.config.model_dump_json()),
            "descriptor": np.array(
                json.dumps({"name": self.descriptor.name, "options": _descriptor_options(self.descriptor)})
            ),
        }
        save_map(path, arrays)

    @classmethod
    def load(cls, path: str | os.PathLike[str], descriptor=None, sensor=None) -> LoopCloser:
        """A map saved by ``save``; ``descriptor`` overrides the one named in the file (same vector length)."""
        _, a = load_map(path)
        try:
            config = LoopCloserConfig.model_validate_json(str(a["config"]))
            described_by = json.loads(str(a["descriptor"]))
            reasons = json.loads(str(a["loop_reasons"]))
        except (KeyError, ValueError, ValidationError) as err:
            raise MapFileError(f"map content is not valid: {err}", path=path) from None
        if descriptor is None:
            from loopclosure.descriptor import load_descriptor

            descriptor = load_descriptor(described_by["name"], sensor=sensor, **described_by["options"])
        closer = cls(descriptor, config, sensor)
        if a["descriptors"].shape[1] != closer.descriptor.dim:
            raise MapFileError(
                f"map descriptors have {a['descriptors'].shape[1]} values, descriptor "
                f"{closer.descriptor.name!r} gives {closer.descriptor.dim}",
                path=path,
            )
        closer._restore(a, reasons)
        return closer

    def merge(self, other: LoopCloser, id_offset: int | None = None) -> list[LoopConstraint]:
        """Merge a second session's map into this one; returns the verified inter-session loops.

        Keyframe ids of ``other`` are shifted by ``id_offset`` (default: one past this map's largest id). The
        strongest inter-session loop anchors ``other``'s graph in this map's world frame; the others are added
        with the usual consistency test. Raises ``DataError`` (nothing merged) when no loop links the sessions.
        Keyframes added after a merge continue the merged session's odometry chain.
        """
        if not self.keyframes or not other.keyframes:
            raise DataError("cannot merge an empty map")
        offset = max(self.keyframes) + 1 if id_offset is None else int(id_offset)
        clash = {k + offset for k in other.keyframes} & set(self.keyframes)
        if clash:
            raise DataError(f"id_offset {offset} makes keyframe ids collide (e.g. {min(clash)})")
        links = self._inter_session_loops(other, offset)
        if not links:
            raise DataError("no verified loop links the two sessions: maps not merged")
        anchor = max(links, key=lambda c: c.num_inliers)
        self._adopt(other, offset, anchor)
        for con in links:
            if con is not anchor and not self.graph.add_loop(
                con.match_id, con.query_id, con.relative_pose, con.information
            ):
                con.accepted, con.reason = False, "inconsistent"
        self.constraints.extend(links)
        return links

    # ----------------------------------------------------------------- internals
    def _describe_or_none(self, points: np.ndarray, intensity: np.ndarray | None, id: int | None) -> np.ndarray | None:
        # An empty or all-out-of-range scan keeps its place in the pose graph but cannot be a loop candidate.
        try:
            return np.asarray(self.descriptor.describe(points, intensity, sensor=self.sensor), dtype=np.float32)
        except EmptyScanError:
            return None

    def _close_loops(self, keyframe: Keyframe) -> list[LoopConstraint]:
        poses = self.graph.poses()
        positions = {k: T[:3, 3] for k, T in poses.items()}
        covariance = self.graph.position_covariance if self.config.detector.gate == "covariance" else None
        accepted: list[LoopConstraint] = []
        for cand in self.detector.candidates(keyframe, positions, covariance):
            guess = invert(poses[cand.match_id]) @ poses[keyframe.id] if self.config.use_odometry_guess else None
            con = self.verifier.verify(keyframe.id, cand.match_id, cand.descriptor_distance, cand.yaw, guess)
            if con.accepted and not self.graph.add_loop(con.match_id, con.query_id, con.relative_pose, con.information):
                con.accepted, con.reason = False, "inconsistent"
            self.constraints.append(con)
            if con.accepted:
                accepted.append(con)
                if len(accepted) >= self.config.max_loops_per_keyframe:
                    break
        return accepted

    def _localize(self, query: PreparedCloud, descriptor: np.ndarray) -> LocalizationResult | None:
        # candidates come best descriptor distance first; the first that verifies is the answer
        for cand in self.detector.rank(descriptor)[: self.config.localization_candidates]:
            reg = self.verifier.register(
                query, self.verifier.get(cand.match_id), self.verifier.initial_guesses(cand.yaw)
            )
            if reg is None or self.verifier.judge(reg) != "accepted":
                continue
            return LocalizationResult(
                pose=self.optimized_poses()[cand.match_id] @ reg.T_match_query,
                match_id=cand.match_id,
                relative_pose=reg.T_match_query,
                fitness=reg.rmse,
                inlier_ratio=reg.inlier_ratio,
                descriptor_distance=cand.descriptor_distance,
            )
        return None

    def _inter_session_loops(self, other: LoopCloser, offset: int) -> list[LoopConstraint]:
        links = []
        for old_id in sorted(other.keyframes):
            kf = other.keyframes[old_id]
            if kf.descriptor is None:
                continue
            for cand in self.detector.rank(kf.descriptor)[: self.config.detector.max_candidates]:
                reg = self.verifier.register(
                    other.verifier.get(old_id),
                    self.verifier.get(cand.match_id),
                    self.verifier.initial_guesses(cand.yaw),
                )
                if reg is None or self.verifier.judge(reg) != "accepted":
                    continue
                links.append(
                    LoopConstraint(
                        query_id=old_id + offset,
                        match_id=cand.match_id,
                        relative_pose=reg.T_match_query,
                        information=reg.information,
                        descriptor_distance=cand.descriptor_distance,
                        fitness=reg.rmse,
                        inlier_ratio=reg.inlier_ratio,
                        yaw_init=reg.yaw_init,
                        accepted=True,
                        reason="accepted",
                        num_inliers=reg.num_inliers,
                    )
                )
                break
        return links

    def _adopt(self, other: LoopCloser, offset: int, anchor: LoopConstraint) -> None:
        """Copy ``other``'s keyframes, odometry and loops into this map, placed by the anchor loop."""
        theirs = other.optimized_poses()
        ours = self.optimized_poses()
        T_world_other = ours[anchor.match_id] @ anchor.relative_pose @ invert(theirs[anchor.query_id - offset])
        base_session = max(k.session for k in self.keyframes.values()) + 1
        previous = None
        for old_id in sorted(other.keyframes):
            original = other.keyframes[old_id]
            kf = dataclasses.replace(original, id=old_id + offset, session=base_session + original.session)
            self.graph.add_pose(kf.id, T_world_other @ theirs[old_id], kf.pose, kf.stamp)
            if previous is not None and previous.session == kf.session:
                self.graph.add_odometry(previous.id, kf.id, invert(previous.pose) @ kf.pose)
            previous = kf
            self.keyframes[kf.id] = kf
            self.verifier.add(kf.id, kf.cloud_ds)
            self.detector.add(kf)
        self._session, self._last = previous.session, previous
        for con in other.constraints:
            moved = dataclasses.replace(con, query_id=con.query_id + offset, match_id=con.match_id + offset)
            if moved.accepted:
                self.graph.add_loop(moved.match_id, moved.query_id, moved.relative_pose, moved.information, check=False)
            self.constraints.append(moved)
        self.graph.add_loop(anchor.match_id, anchor.query_id, anchor.relative_pose, anchor.information, check=False)
        self.graph.optimize(iterations=3)

    def _restore(self, a: dict[str, np.ndarray], reasons: list[str]) -> None:
        offsets = a["cloud_offsets"]
        previous = None
        for row, id in enumerate(a["ids"].tolist()):
            kf = Keyframe(
                id=id,
                frame_index=int(a["frame_index"][row]),
                stamp=float(a["stamps"][row]),
                pose=a["odometry_poses"][row].copy(),
                points=None,
                intensity=None,
                cloud_ds=a["cloud_points"][offsets[row] : offsets[row + 1]].copy(),
                descriptor=a["descriptors"][row].copy() if a["described"][row] else None,
                travelled=float(a["travelled"][row]),
                session=int(a["sessions"][row]),
            )
            # the saved optimum is the initial estimate, so re-solving the same factors stays there
            self.graph.add_pose(id, a["optimized_poses"][row], kf.pose, kf.stamp)
            if previous is None:
                self.graph.add_prior(id, a["optimized_poses"][row])
            elif previous.session == kf.session:
                self.graph.add_odometry(previous.id, id, invert(previous.pose) @ kf.pose)
            previous = kf
            self.keyframes[id] = kf
            self.verifier.add(id, kf.cloud_ds)
            self.detector.add(kf)
        self._session, self._last = (previous.session, previous) if previous is not None else (0, None)
        for row, reason in enumerate(reasons):
            query_id, match_id, num_inliers = (int(v) for v in a["loop_ids"][row])
            scores = a["loop_scores"][row]
            con = LoopConstraint(
                query_id=query_id,
                match_id=match_id,
                relative_pose=a["loop_poses"][row].copy(),
                information=a["loop_information"][row].copy(),
                descriptor_distance=float(scores[0]),
                fitness=float(scores[1]),
                inlier_ratio=float(scores[2]),
                yaw_init=float(scores[3]),
                accepted=bool(a["loop_accepted"][row]),
                reason=reason,
                num_inliers=num_inliers,
            )
            if con.accepted:
                self.graph.add_loop(con.match_id, con.query_id, con.relative_pose, con.information, check=False)
            self.constraints.append(con)
        # No solve here: the saved optimum stays the estimate (bit for bit) until the next keyframe or merge
        # brings the restored factors into iSAM2.


def _checked_scan(
    points: np.ndarray, intensity: np.ndarray | None, id: int | None
) -> tuple[np.ndarray, np.ndarray | None]:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] < 3:
        raise DataError(f"points must be an (N, 3) array, got shape {points.shape}", frame=id)
    points = points[:, :3]
    if not np.all(np.isfinite(points)):
        raise NonFiniteError(f"{int((~np.isfinite(points)).any(axis=1).sum())} points are NaN or infinite", frame=id)
    if intensity is not None:
        intensity = np.asarray(intensity).reshape(-1)
        if len(intensity) != len(points):
            raise DataError(f"{len(intensity)} intensity values for {len(points)} points", frame=id)
    return points, intensity


def _descriptor_options(descriptor) -> dict:
    """Options that rebuild the descriptor by name (Scan Context's config; a network's weights are not stored)."""
    config = getattr(descriptor, "config", None)
    return dataclasses.asdict(config) if dataclasses.is_dataclass(config) else {}
