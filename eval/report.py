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
from eval.metrics.loops import RevisitParams, score_closures
from eval.runfiles import read_run
from odometry.base.files import atomic_write, write_json
from odometry.base.loop_truth import loop_truth
from odometry.base.trajectory_metrics import ate, trajectory_figures
from odometry.base.trajectory_plot import Loops, Track, save_trajectory_figure, trajectory_figure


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
    revisit: RevisitParams | None = None,
) -> Path:
    """Report on a ``loopclosure slam`` output folder (see `eval.runfiles`); returns the report path."""
    run = read_run(run_dir, gt_poses)
    folder = Path(out_dir) if out_dir else run.path / "report"
    folder.mkdir(parents=True, exist_ok=True)
    report = Report(f"SLAM run {run.path.name}", folder)
    estimates = {"with loop closure": run.poses}
    if run.odometry_poses is not None:
        estimates = {"odometry only": run.odometry_poses, **estimates}
    if run.gt_poses is not None:
        _trajectory_section(report, run.gt_poses, estimates)
    else:
        report.text("No ground truth (`gt_poses_kitti.txt` or `--gt-poses`): trajectory error is not computed.")
    report.image(_trajectory_plot(run, estimates, folder / "trajectories.png"), "trajectories with loop closures")
    if run.loops is not None:
        _loops_section(report, run, revisit or RevisitParams())
    report.figures["summary"] = run.summary
    return report.write()


def _trajectory_plot(run, estimates: dict[str, np.ndarray], path: Path) -> Path:
    """`odometry.base.trajectory_plot`'s figure, the same as the run's own trajectory.png."""
    roles = {"odometry only": "odometry", "with loop closure": "ours"}
    tracks = [Track(name, poses, roles[name]) for name, poses in estimates.items()]
    loops, count = None, ""
    if run.loops is not None and run.loops.accepted.any():
        query, match, relative = run.loops.accepted_loops()
        true = None
        if run.gt_poses is not None and len(run.gt_poses) == len(run.poses):
            judged = loop_truth(run.gt_poses, query, match, relative)
            true, count = judged.true, f", {judged.false_count} false"
        loops = Loops(np.column_stack([query, match]), on="with loop closure", true=true)
    accepted = 0 if loops is None else len(loops.frames)
    title = f"SLAM run {run.path.name}: {len(run.poses)} frames, {accepted} loops{count}"
    return save_trajectory_figure(trajectory_figure(tracks, run.gt_poses, title, loops), path)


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


def _loops_section(report: Report, run, params: RevisitParams) -> None:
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
    scores = score_closures(run.gt_poses, *loops.accepted_loops(), params)
    report.figures["loops"]["against_ground_truth"] = scores
    truth = scores["truth"]
    report.text(
        f"A loop is false when its relative pose is off the ground truth's by more than {truth['translation_m']:g} m "
        f"or {truth['rotation_deg']:g} deg. A revisit is a stretch of at most {params.window_m:g} m of travel within "
        f"{params.radius_m:g} m of a place passed more than {params.exclude_recent_m:g} m earlier; it is missed "
        "when no true loop has its query frame in it."
    )
    report.table(
        ["accepted", "true", "false", "precision", "revisits", "missed", "worst error"],
        [
            [
                scores["accepted"],
                scores["true"],
                scores["false"],
                scores["precision"],
                scores["revisits"],
                scores["missed_revisits"],
                f"{scores['max_translation_error_m']:.3f} m, {scores['max_rotation_error_deg']:.2f} deg",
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
