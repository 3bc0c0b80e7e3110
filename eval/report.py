"""Markdown reports that embed the evaluation's PNGs beside its tables.

- `run_report(run_dir)`: one SLAM run folder: trajectory error before/after loop closure, the accepted and
  rejected closures against the ground truth, trajectories with loops drawn.
- `sequence_report(sequence, descriptors, out_dir)`: within-sequence loop detection per descriptor: PR
  curves, descriptor distance matrix, k-means clusters on the trajectory.
- `sessions_report(sequences, descriptors, out_dir)`: cross-session retrieval (Recall@N curves) per descriptor.

Each writes ``report.md`` and ``figures.json`` (every number in the tables) into its folder.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence as Seq
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path

import numpy as np

from eval import plots
from eval.groundtruth import LoopParams, loop_ground_truth
from eval.metrics.loops import loop_precision_recall
from eval.runfiles import read_run
from odometry.base.files import atomic_write, write_json
from odometry.base.trajectory_metrics import align_trajectory, ate, trajectory_figures


@dataclass
class Report:
    """A Markdown document built section by section; images are linked relative to the report."""

    title: str
    folder: Path
    lines: list[str] = field(default_factory=list)
    figures: dict = field(default_factory=dict)

    def heading(self, text: str, level: int = 2) -> None:
        self.lines += [f"{'#' * level} {text}", ""]

    def text(self, text: str) -> None:
        self.lines += [text, ""]

    def table(self, headers: Seq[str], rows: Seq[Seq]) -> None:
        self.lines.append("| " + " | ".join(headers) + " |")
        self.lines.append("|" + "---|" * len(headers))
        for row in rows:
            self.lines.append("| " + " | ".join(_cell(v) for v in row) + " |")
        self.lines.append("")

    def image(self, path: Path, caption: str) -> None:
        self.lines += [f"![{caption}]({Path(path).relative_to(self.folder).as_posix()})", ""]

    def write(self) -> Path:
        with atomic_write(self.folder / "report.md") as handle:
            handle.write("\n".join([f"# {self.title}", "", *self.lines]))
        write_json(self.folder / "figures.json", self.figures)
        return self.folder / "report.md"


def _cell(value) -> str:
    if isinstance(value, float | np.floating):
        return "n/a" if not np.isfinite(value) else f"{value:.4g}"
    return str(value)


# ----------------------------------------------------------------------------------------------- SLAM run


def run_report(
    run_dir: str | PathLike[str],
    gt_poses: str | PathLike[str] | None = None,
    out_dir: str | PathLike[str] | None = None,
    loop_params: LoopParams | None = None,
) -> Path:
    """Report on a ``loopclosure slam`` output folder (see `eval.runfiles`); returns the report path."""
    run = read_run(run_dir, gt_poses)
    folder = Path(out_dir) if out_dir else run.path / "report"
    folder.mkdir(parents=True, exist_ok=True)
    report = Report(f"SLAM run {run.path.name}", folder)
    trajectories = {"with loop closure": run.poses}
    if run.odometry_poses is not None:
        trajectories = {"odometry only": run.odometry_poses, **trajectories}
    if run.gt_poses is not None:
        trajectories = {"ground truth": run.gt_poses, **trajectories}
        _trajectory_section(report, run.gt_poses, {k: v for k, v in trajectories.items() if k != "ground truth"})
    else:
        report.text("No ground truth (`gt_poses_kitti.txt` or `--gt-poses`): trajectory error is not computed.")
    accepted = run.loops.accepted_frames if run.loops is not None else np.zeros((0, 2), int)
    figure = plots.plot_trajectories(
        {k: _align_for_plot(run.gt_poses, v) for k, v in trajectories.items()},
        folder / "trajectories.png",
        loops=accepted,
        title="Trajectories (top view) with accepted loop closures",
    )
    report.image(figure, "trajectories with loop closures")
    if run.loops is not None:
        _loops_section(report, run, loop_params or LoopParams())
    report.figures["summary"] = run.summary
    return report.write()


def _align_for_plot(gt: np.ndarray | None, poses: np.ndarray) -> np.ndarray:
    # Drawn in the ground truth's frame: an SE(3)-aligned estimate overlays the reference.
    if gt is None or poses is gt or len(gt) != len(poses):
        return poses

    return align_trajectory(gt, poses, "se3")[0]


def _trajectory_section(report: Report, gt: np.ndarray, estimates: dict[str, np.ndarray]) -> None:
    report.heading("Trajectory error")
    rows = []
    for name, est in estimates.items():
        figures = trajectory_figures(gt, est)
        # Sim(3) shows what a scale error would add (none for a LiDAR, which measures metres).
        figures["ate_sim3_rmse_m"] = ate(gt, est, "sim3")["rmse"]
        report.figures[f"trajectory/{name}"] = figures
        rows.append(
            [
                name,
                figures["ate_rmse_m"],
                figures["ate_sim3_rmse_m"],
                figures["ate_rotation_rmse_deg"],
                figures["kitti_t_pct"],
                figures["kitti_r_deg_per_100m"],
            ]
        )
    report.table(["trajectory", "ATE SE(3) m", "ATE Sim(3) m", "rot RMSE deg", "KITTI t %", "KITTI deg/100 m"], rows)


def _loops_section(report: Report, run, params: LoopParams) -> None:
    loops = run.loops
    report.heading("Loop closures")
    reasons = Counter(r for r, a in zip(loops.reason, loops.accepted, strict=True) if not a)
    report.table(
        ["tried", "accepted", "rejected", "rejection reasons"],
        [[len(loops), int(loops.accepted.sum()), int((~loops.accepted).sum()), _reasons(reasons)]],
    )
    report.figures["loops"] = {"tried": len(loops), "accepted": int(loops.accepted.sum()), "rejected": dict(reasons)}
    if run.gt_poses is None:
        return
    stamps = run.stamps if run.stamps is not None and len(run.stamps) == len(run.gt_poses) else None
    stamps = stamps if stamps is not None else np.arange(len(run.gt_poses)) / 10.0
    gt = loop_ground_truth(run.gt_poses[:, :3, 3], stamps, params)
    scores = loop_precision_recall(
        loops.accepted_frames, gt.positions, np.flatnonzero(gt.is_revisit), params.revisit_radius
    )
    report.figures["loops"]["against_ground_truth"] = scores
    report.text(
        f"Against the ground truth (revisit <= {params.revisit_radius} m, {params.exclusion_s} s exclusion): "
        f"{gt.is_revisit.sum()} frames revisit a place."
    )
    report.table(
        ["accepted", "correct", "wrong", "precision", "recall (revisit frames closed)", "worst gap m"],
        [
            [
                scores["accepted"],
                scores["true_positives"],
                scores["false_positives"],
                scores["precision"],
                scores["recall"],
                scores["max_error_m"],
            ]
        ],
    )


def _reasons(reasons: Counter) -> str:
    return ", ".join(f"{k} ({v})" for k, v in reasons.most_common()) or "none"


# ------------------------------------------------------------------------------------ descriptor reports


def sequence_report(
    sequence,
    descriptors: dict,
    out_dir: str | PathLike[str],
    every: int = 1,
    params: LoopParams | None = None,
    clusters: int = 8,
    frames: Seq[int] | None = None,
) -> Path:
    """Within-sequence loop detection per descriptor (name -> `Descriptor`) on every ``every``-th frame.

    ``frames`` (sorted frame indices) replaces the regular ``every`` sampling, e.g. to keep a test small.
    """
    from eval.protocols.describe import describe_sequence, pairwise_distances
    from eval.protocols.loops import evaluate_loops

    params = params or LoopParams()
    folder = Path(out_dir)
    folder.mkdir(parents=True, exist_ok=True)
    report = Report(f"Loop detection on {sequence.name}", folder)
    if sequence.positions is None:
        from odometry.base.errors import DataError

        raise DataError(f"{sequence.name} has no ground-truth positions: loop detection cannot be scored")
    indices = np.arange(0, len(sequence), every) if frames is None else np.unique(np.asarray(frames, dtype=int))
    positions, stamps = sequence.positions[indices], sequence.stamps[indices]
    gt = loop_ground_truth(positions, stamps, params)
    report.text(
        f"{len(indices)} frames, {len(gt.queries)} queries with candidates, "
        f"{int(gt.is_revisit.sum())} revisiting (<= {params.revisit_radius} m, > {params.exclusion_s} s earlier)."
    )
    curves, rows = {}, []
    for name, descriptor in descriptors.items():
        values = describe_sequence(sequence, descriptor, indices)
        result = evaluate_loops(values, gt, descriptor)
        curves[name] = result.curve
        report.figures[f"loops/{name}"] = result.as_dict()
        rows.append(
            [name, result.curve.f1max, result.curve.average_precision, result.recall_at_1, len(result.queries.query)]
        )
        distances = pairwise_distances(descriptor, values, values)
        stem = name.replace("/", "_")
        report.heading(f"{name}: descriptor space", 3)
        report.image(
            plots.plot_distance_matrix(distances, folder / f"distances_{stem}.png", f"{name}: distance matrix"),
            f"{name} distance matrix",
        )
        labels = plots.kmeans_labels(values, clusters)
        report.image(
            plots.plot_clusters(
                positions,
                labels,
                folder / f"clusters_{stem}.png",
                f"{name}: k-means clusters (k={clusters}) on the trajectory",
            ),
            f"{name} clusters",
        )
    summary = Report("", folder)
    summary.heading("Loop detection")
    summary.table(["descriptor", "F1max", "AP", "Recall@1 %", "queries"], rows)
    summary.image(plots.plot_pr_curves(curves, folder / "pr_curves.png", sequence.name), "PR curves")
    summary.image(
        plots.plot_trajectories(
            {"ground truth": positions},
            folder / "trajectory.png",
            gt.pairs[:, :],
            title=f"{sequence.name}: ground-truth revisits",
        ),
        "trajectory with revisits",
    )
    report.lines = summary.lines + report.lines
    return report.write()


def sessions_report(
    sequences: Seq, descriptors: dict, out_dir: str | PathLike[str], radius: float = 10.0, every: int = 1
) -> Path:
    """Cross-session retrieval (PointNetVLAD protocol) per descriptor over several sessions of one place."""
    from eval.protocols.describe import descriptor_ranker
    from eval.protocols.pnv import evaluate_runs, runs_from_sequences

    folder = Path(out_dir)
    folder.mkdir(parents=True, exist_ok=True)
    report = Report(f"Cross-session retrieval over {len(sequences)} sessions", folder)
    recalls, rows = {}, []
    for name, descriptor in descriptors.items():
        runs = runs_from_sequences(sequences, descriptor, every)
        result = evaluate_runs(runs, radius, ranker=descriptor_ranker(descriptor))
        recalls[name] = result.recall
        report.figures[f"retrieval/{name}"] = result.as_dict()
        rows.append([name, result.recall_at_1, result.one_percent, len(result.pairs)])
    report.heading("Recall")
    report.text(f"True neighbours within {radius} m; mean over ordered pairs of different sessions.")
    report.table(["descriptor", "Recall@1 %", "Recall@1% %", "pairs"], rows)
    report.image(plots.plot_recall_at_n(recalls, folder / "recall_at_n.png", "Cross-session"), "Recall@N")
    first = sequences[0]
    report.image(
        plots.plot_trajectories(
            {s.name: s.positions for s in sequences}, folder / "sessions.png", title="Sessions (top view)"
        ),
        f"sessions of {first.name}",
    )
    return report.write()


__all__ = ["Report", "run_report", "sequence_report", "sessions_report"]
