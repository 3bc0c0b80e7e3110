"""The ``loopclosure-eval`` evaluation commands; `register` adds them to the typer app of `eval.cli`.

Each command prints a rich table and, with ``--json PATH``, writes its figures as JSON.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import typer
from rich import box
from rich.console import Console
from rich.table import Table

from loopclosure.cli import positive
from odometry.base.errors import LoopClosureError
from odometry.base.files import write_json

console = Console()


def fail(err: Exception) -> None:
    console.print(f"[bold red]error:[/] {err}")
    raise typer.Exit(2)


def show(title: str, headers: list[str], rows: list[list]) -> None:
    """A table without column rules, numbers right-aligned: a table of 6-8 columns still reads at 80."""
    table = Table(title=title, box=box.SIMPLE_HEAD, show_edge=False, pad_edge=False, collapse_padding=True)
    for header in headers:
        table.add_column(header, justify="left" if header == headers[0] else "right")
    for row in rows:
        table.add_row(*(_fmt(v) for v in row))
    console.print(table)


def _fmt(value) -> str:
    if isinstance(value, float | np.floating):
        return "n/a" if not np.isfinite(value) else f"{value:.4g}"
    return str(value)


def save_figures(path: Path | None, figures: dict) -> None:
    """``--json PATH``: the figures as strict JSON (NaN as null)."""
    if path is None:
        return
    write_json(path, figures)
    console.print(f"wrote {path}")


# --------------------------------------------------------------------------------------------- trajectory


def trajectory(
    gt: Path = typer.Option(..., "--gt", help="ground-truth trajectory (KITTI 12 values or TUM 8 values per line)"),
    est: Path = typer.Option(..., "--est", help="estimated trajectory, same format"),
    fmt: str = typer.Option("auto", "--format", help="kitti | tum | auto (by the number of columns)"),
    align: str = typer.Option("se3", help="se3 | sim3 | origin | none"),
    max_diff: float = typer.Option(0.01, min=0, help="TUM: largest stamp difference (s) that associates two poses"),
    json_path: Path = typer.Option(None, "--json", help="write the figures here"),
    plot: Path = typer.Option(None, "--plot", help="PNG: both trajectories (aligned), the error and height along them"),
) -> None:
    """ATE (after alignment), RPE (1 frame, 100 m) and the KITTI devkit segment error of an estimate."""
    from odometry.base.pose_files import read_trajectory
    from odometry.base.trajectory_metrics import associate, rpe, trajectory_figures

    try:
        gt_stamps, gt_poses = read_trajectory(gt, fmt)
        est_stamps, est_poses = read_trajectory(est, fmt)
        pair = associate(gt_poses, est_poses, gt_stamps, est_stamps, max_diff)
        figures = {**trajectory_figures(pair.gt, pair.est, align), "align": align, "poses": len(pair.gt)}
        stamps = {"gt_stamps": gt_stamps, "est_stamps": est_stamps, "max_diff": max_diff}
        figures["rpe_1_frame"] = rpe(gt_poses, est_poses, 1, "frames", **stamps)
        figures["rpe_100_m"] = rpe(gt_poses, est_poses, 100.0, "m", **stamps) if _long_enough(gt_poses) else None
    except LoopClosureError as err:
        fail(err)
    f = figures
    rows = [
        [f"ATE ({align})", f["ate_rmse_m"], f["ate_mean_m"], f["ate_median_m"], f["ate_max_m"], f"{f['poses']} poses"],
        ["ATE rotation (deg)", f["ate_rotation_rmse_deg"], "", "", "", ""],
        ["RPE 1 frame (m)", *(figures["rpe_1_frame"][s] for s in ("rmse", "mean", "median", "max")), ""],
    ]
    if figures["rpe_100_m"]:
        r = figures["rpe_100_m"]
        rows.append(["RPE 100 m (m)", r["rmse"], r["mean"], r["median"], r["max"], f"{r['pairs']} pairs"])
    rows.append(["KITTI t %", f["kitti_t_pct"], "", "", "", f"{f['kitti_segments']} segments"])
    rows.append(["KITTI deg/100 m", f["kitti_r_deg_per_100m"], "", "", "", ""])
    show(f"{est.name} vs {gt.name}", ["metric", "rmse / value", "mean", "median", "max", "over"], rows)
    save_figures(json_path, figures)
    if plot is not None:
        from odometry.base.trajectory_plot import Track, save_trajectory_figure, trajectory_figure

        track = Track(f"{est.name}", pair.est, "ours")
        figure = trajectory_figure([track], pair.gt, f"{est.name} vs {gt.name} ({len(pair.gt)} poses)", align=align)
        console.print(f"wrote {save_trajectory_figure(figure, plot)}")


def _long_enough(poses: np.ndarray) -> bool:
    from odometry.base.geometry import path_length

    return path_length(poses) > 200.0


# ------------------------------------------------------------------------------------------------ loops


def loops(
    run: Path = typer.Argument(..., help="a SLAM run folder or its loops.csv"),
    gt_poses: Path = typer.Option(
        None, "--gt-poses", help="ground truth of every frame, KITTI format (default: the run's gt_poses_kitti.txt)"
    ),
    revisit: float = typer.Option(
        5.0, callback=positive, help="a frame revisits a place this close (m) to an earlier one"
    ),
    exclusion_m: float = typer.Option(30.0, min=0, help="... that lies at least this far back along the route (m)"),
    window_m: float = typer.Option(
        20.0, callback=positive, help="revisits are windows of this much travel (m), each closed or missed"
    ),
    json_path: Path = typer.Option(None, "--json", help="write the figures here"),
) -> None:
    """True and false accepted loops (by relative pose), missed revisits, and how descriptor distance ranks
    the candidates."""
    from eval.metrics.loops import RevisitParams, distance_pr_curve, score_closures
    from eval.runfiles import read_loops_csv
    from odometry.base.errors import DataError
    from odometry.base.pose_files import read_kitti_poses

    try:
        csv_path = run / "loops.csv" if run.is_dir() else run
        table = read_loops_csv(csv_path)
        gt_file = gt_poses or csv_path.parent / "gt_poses_kitti.txt"
        if not gt_file.is_file():
            raise DataError("no ground truth: the run folder has no gt_poses_kitti.txt; give --gt-poses", path=gt_file)
        gt = read_kitti_poses(gt_file)
        params = RevisitParams(radius_m=revisit, exclude_recent_m=exclusion_m, window_m=window_m)
        scores = score_closures(gt, *table.accepted_loops(), params)
        frames = np.column_stack([table.query_frame, table.match_frame])
        # Candidates, before verification, are a question of place recognition: is the match the same place?
        same_place = np.linalg.norm(gt[frames[:, 0], :3, 3] - gt[frames[:, 1], :3, 3], axis=1) <= revisit
        scored = np.isfinite(table.descriptor_distance)
        candidates = (
            distance_pr_curve(table.descriptor_distance[scored], same_place[scored]).as_dict()
            if same_place[scored].any()
            else None
        )
    except LoopClosureError as err:
        fail(err)
    figures = {"closures": scores, "candidates_by_descriptor_distance": candidates, "tried": len(table)}
    truth = scores["truth"]
    rows = [
        ["tried candidates", len(table)],
        ["accepted", scores["accepted"]],
        ["true / false", f"{scores['true']} / {scores['false']}"],
        ["false: relative pose off by", f"> {truth['translation_m']:g} m or > {truth['rotation_deg']:g} deg"],
        ["precision", scores["precision"]],
        [f"revisits ({window_m:g} m windows within {revisit:g} m)", scores["revisits"]],
        ["missed revisits (no true loop)", scores["missed_revisits"]],
        ["worst loop error", f"{scores['max_translation_error_m']:.3f} m, {scores['max_rotation_error_deg']:.2f} deg"],
    ]
    if candidates:
        rows += [
            ["candidates F1max", candidates["f1max"]],
            ["  at descriptor distance", candidates["f1max_threshold"]],
            ["candidates AP", candidates["ap"]],
        ]
    show(f"loops of {csv_path}", ["figure", "value"], rows)
    save_figures(json_path, figures)


# ----------------------------------------------------------------------------------------------- recall


def _descriptor(name: str, weights: Path | None, sensor=None):
    from loopclosure.descriptor import load_descriptor

    if weights is not None:
        return load_descriptor(weights, sensor=sensor)
    return load_descriptor(name, sensor=sensor)


def _open_all(uris: list[str]):
    from odometry.datasets import open_sequence, parse_uri

    sequences = []
    for uri in uris:
        parsed = parse_uri(uri)
        if parsed.scheme == "sim" and "sessions" in parsed.options and "session" not in parsed.options:
            from odometry.sim import open_sessions

            sequences += open_sessions(uri)
        else:
            sequences.append(open_sequence(uri))
    return sequences


def recall(
    uris: list[str] = typer.Argument(..., help="sequence URIs (pnv: 2+ runs, or one sim:campus?sessions=N)"),
    protocol: str = typer.Option("pnv", help="pnv | kitti | loops"),
    descriptor: str = typer.Option("scancontext", help="scancontext | minkunext-si"),
    weights: Path = typer.Option(None, help="MinkUNeXt-SI checkpoint (implies minkunext-si)"),
    radius: float = typer.Option(
        None, callback=positive, help="true-positive radius (m); default: the paper's for the dataset"
    ),
    every: int = typer.Option(1, min=1, help="use every N-th scan"),
    exclusion_s: float = typer.Option(30.0, min=0, help="loops: exclusion window (s)"),
    revisit: float = typer.Option(3.0, callback=positive, help="loops: revisit radius (m)"),
    json_path: Path = typer.Option(None, "--json", help="write the figures here"),
    plot: Path = typer.Option(None, "--plot", help="PNG: Recall@N curve (pnv, kitti) or PR curve (loops)"),
    save_gt: Path = typer.Option(None, "--save-gt", help="loops: write the ground truth used (.json or .npz)"),
) -> None:
    """Retrieval recall: cross-session (PointNetVLAD), KITTI 170 s split, or within-sequence loop detection."""
    from eval import plots
    from eval.protocols.describe import describe_sequence, descriptor_ranker

    try:
        sequences = _open_all(uris)
        desc = _descriptor(descriptor, weights, sequences[0].sensor)
        ranker = descriptor_ranker(desc)
        if protocol == "pnv":
            from eval.protocols.pnv import PAPER_RADII, evaluate_runs, runs_from_sequences

            r = radius or PAPER_RADII.get(_scheme(uris[0]), 25.0)
            result = evaluate_runs(runs_from_sequences(sequences, desc, every), r, ranker=ranker)
            figures = {**result.as_dict(), "radius": r}
            rows = [
                [p["database"], p["query"], p["recall_at_1"], p["recall_at_1_percent"], p["evaluated"]]
                for p in figures["pairs"]
            ]
            rows.append(["mean", "", result.recall_at_1, result.one_percent, ""])
            show(
                f"cross-session recall ({desc.name}, {r} m)", ["database", "query", "R@1 %", "R@1% %", "queries"], rows
            )
            curve = {desc.name: result.recall}
        elif protocol == "kitti":
            from eval.protocols.kitti import KittiProtocol, evaluate_kitti, kitti_split

            seq = sequences[0]
            proto = KittiProtocol(radius=radius or KittiProtocol.radius)
            database, queries = kitti_split(seq.stamps, _positions(seq), proto)
            db_desc = describe_sequence(seq, desc, database)
            q_desc = describe_sequence(seq, desc, queries)
            pos = _positions(seq)
            result = evaluate_kitti(db_desc, q_desc, pos[database], pos[queries], proto.radius, ranker)
            figures = {
                "recall_at_1": result.recall_at_1,
                "recall_at_1_percent": result.one_percent,
                "recall_at_n": result.recall.tolist(),
                "database": len(database),
                "queries": len(queries),
                "evaluated": result.evaluated,
                "threshold": result.threshold,
                "radius": proto.radius,
            }
            show(
                f"KITTI generalisation ({desc.name})",
                ["database", "queries", "evaluated", "R@1 %", "R@1% %"],
                [[len(database), len(queries), result.evaluated, result.recall_at_1, result.one_percent]],
            )
            curve = {desc.name: result.recall}
        elif protocol == "loops":
            from eval.groundtruth import LoopParams, loop_ground_truth
            from eval.protocols.loops import evaluate_loops

            seq = sequences[0]
            indices = np.arange(0, len(seq), every)
            params = LoopParams(revisit_radius=revisit, exclusion_s=exclusion_s)
            gt = loop_ground_truth(_positions(seq)[indices], seq.stamps[indices], params)
            if save_gt is not None:
                from eval.groundtruth import save_ground_truth

                console.print(f"wrote {save_ground_truth(save_gt, gt)}")
            result = evaluate_loops(describe_sequence(seq, desc, indices), gt, desc)
            figures = result.as_dict()
            show(
                f"loop detection on {seq.name} ({desc.name})",
                ["F1max", "AP", "Recall@1 %", "queries", "revisits"],
                [
                    [
                        figures["f1max"],
                        figures["ap"],
                        figures["recall_at_1"],
                        figures["queries"],
                        figures["revisit_queries"],
                    ]
                ],
            )
            curve = None
            if plot is not None:
                plots.plot_pr_curves({desc.name: result.curve}, plot, seq.name)
        else:
            raise typer.BadParameter(f"unknown protocol {protocol!r}: use pnv, kitti or loops")
    except LoopClosureError as err:
        fail(err)
    save_figures(json_path, figures)
    if plot is not None and curve is not None:
        plots.plot_recall_at_n(curve, plot, protocol)
    if plot is not None:
        console.print(f"wrote {plot}")


def _scheme(uri: str) -> str:
    from odometry.datasets import parse_uri

    return parse_uri(uri).scheme


def _positions(sequence) -> np.ndarray:
    from odometry.base.errors import DataError

    positions = sequence.positions
    if positions is None:
        raise DataError(f"{sequence.name} has no ground-truth positions")
    return positions


# ----------------------------------------------------------------------------------------------- report


def report(
    run: Path = typer.Argument(..., help="a SLAM run folder"),
    gt_poses: Path = typer.Option(None, "--gt-poses", help="ground truth (default: the folder's gt_poses_kitti.txt)"),
    out: Path = typer.Option(None, "--out", help="report folder (default RUN/report)"),
) -> None:
    """Markdown report of a SLAM run: trajectory error before/after loop closure, closures, plots."""
    from eval.report import run_report

    try:
        path = run_report(run, gt_poses, out)
    except LoopClosureError as err:
        fail(err)
    figures = json.loads((path.parent / "figures.json").read_text())
    rows = [
        [name.split("/", 1)[1], f["ate_rmse_m"], f["kitti_t_pct"]]
        for name, f in figures.items()
        if name.startswith("trajectory/")
    ]
    if rows:
        show(f"run {run.name}", ["trajectory", "ATE SE(3) m", "KITTI t %"], rows)
    console.print(f"wrote {path}")


# ------------------------------------------------------------------------------------------ paper tables


def paper_tables(
    model: list[str] = typer.Option(
        ..., "--model", help="LABEL=CHECKPOINT (e.g. USyd=usyd.pt) or LABEL=scancontext; repeat for more models"
    ),
    oxford: Path = typer.Option(None, help="PointNetVLAD benchmark root (Oxford runs)"),
    usyd: Path = typer.Option(None, help="USyd root (weeks/output_weekNN)"),
    kitti: Path = typer.Option(None, help="KITTI odometry root (sequences/00, poses/00.txt)"),
    nclt: Path = typer.Option(None, help="NCLT root (date folders)"),
    arvc: Path = typer.Option(None, help="ARVC root (one folder per run)"),
    boxes: Path = typer.Option(None, help='JSON {"usyd": [[northing, easting, half_width], ...], ...}'),
    every: int = typer.Option(1, min=1, help="use every N-th scan (quick looks; the paper uses all)"),
    json_path: Path = typer.Option(None, "--json", help="write the figures here"),
) -> None:
    """Recall@1 / Recall@1% tables laid out like the paper's (training, KITTI, NCLT/ARVC generalisation)."""
    from eval.paper import paper_tables as build
    from loopclosure.descriptor import load_descriptor

    roots = {k: v for k, v in dict(oxford=oxford, usyd=usyd, kitti=kitti, nclt=nclt, arvc=arvc).items() if v}
    if not roots:
        raise typer.BadParameter("give at least one dataset root (--oxford, --usyd, --kitti, --nclt, --arvc)")
    models = {}
    for text in model:
        label, sep, source = text.partition("=")
        if not sep:
            raise typer.BadParameter(f"--model {text!r}: expected LABEL=CHECKPOINT")
        models[label] = lambda source=source: load_descriptor(source)
    try:
        chosen_boxes = json.loads(boxes.read_text()) if boxes else None
        tables = build(models, roots, chosen_boxes, every)
    except (LoopClosureError, json.JSONDecodeError) as err:
        fail(err)
    for dataset, row in tables.training.items():
        show(
            f"training results: {dataset}",
            ["model", "Recall@1 %", "Recall@1% %", "note"],
            [[m, c.recall_at_1, c.recall_at_1_percent, c.note] for m, c in row.items()],
        )
    if tables.kitti:
        show(
            "generalisation: KITTI 00",
            ["trained on", "Recall@1% %", "Recall@1 %", "note"],
            [[m, c.recall_at_1_percent, c.recall_at_1, c.note] for m, c in tables.kitti.items()],
        )
    if tables.others:
        show(
            "generalisation: NCLT / ARVC",
            ["trained on", "evaluated on", "Recall@1% %", "Recall@1 %", "note"],
            [[m, d, c.recall_at_1_percent, c.recall_at_1, c.note] for (m, d), c in tables.others.items()],
        )
    save_figures(json_path, tables.as_dict())


def register(app: typer.Typer) -> None:
    """Add the evaluation commands to ``app``."""
    app.command()(trajectory)
    app.command()(loops)
    app.command()(recall)
    app.command()(report)
    app.command()(compare)
    app.command("paper-tables")(paper_tables)


# ---------------------------------------------------------------------------------------------- compare


def compare(
    uri: str = typer.Argument(..., help="sequence URI with ground truth, e.g. sim:town or kitti:/data/kitti?seq=00"),
    out: Path = typer.Option(Path("compare"), "--out", help="folder for the runs and report.md"),
    baselines: bool = typer.Option(True, help="also run kiss-slam 0.0.2 and map_closures 2.2.0"),
    create_venv: bool = typer.Option(False, help="build ~/.cache/loopclosure/baselines-venv if missing (~1 GB)"),
    max_frames: int = typer.Option(None, min=1, help="our pipeline: only the first N frames"),
    json_path: Path = typer.Option(None, "--json", help="write the figures here"),
) -> None:
    """All methods on one sequence: KISS-ICP odometry, ours + Scan Context / MinkUNeXt-SI, kiss-slam, MapClosures."""
    from eval.compare import BASELINES, add_ratios, reference_row
    from eval.compare import compare as run_compare

    try:
        path, rows = run_compare(
            uri, out, baselines=BASELINES if baselines else (), create_venv=create_venv, max_frames=max_frames
        )
    except LoopClosureError as err:
        fail(err)
    figures = {row.name: row.figures() for row in rows}
    reference = reference_row(rows, figures)
    add_ratios(figures, reference)
    show(
        f"comparison on {uri}" + (f" (x: {reference} / row)" if reference else ""),
        ["method", "ATE m", "KITTI t%", "loops", "time s", "fps", "ATE x", "fps x"],
        [
            [
                n,
                f.get("ate_rmse_m", float("nan")),
                f.get("kitti_t_pct", float("nan")),
                *("" if f[key] is None else f[key] for key in ("closures", "seconds", "fps", "ate_ratio", "fps_ratio")),
            ]
            for n, f in figures.items()
        ],
    )
    for name, f in figures.items():
        if f["note"]:
            console.print(f"{name}: {f['note']}")
    save_figures(json_path, figures)
    console.print(f"wrote {path}")
