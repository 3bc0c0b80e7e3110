"""The evaluation's figures, as PNG files: PR curves, Recall@N, trajectories with loops, distance matrix, clusters.

Figures are built on `matplotlib.figure.Figure` (Agg canvas, no pyplot state), so plotting works headless
and from threads. Every plot has a title, labelled axes and a legend where there is more than one series.
"""

from __future__ import annotations

from collections.abc import Mapping
from os import PathLike
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from eval.metrics.loops import PRCurve
from odometry.base.errors import DataError
from odometry.base.trajectory_plot import END_STYLE, LOOP_COLOUR, ROLE_STYLES, START_STYLE, ground_plane_axes

DPI = 120


def _save(fig: Figure, path: str | PathLike[str]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    return path


def plot_pr_curves(curves: Mapping[str, PRCurve], path: str | PathLike[str], title: str = "Loop detection") -> Path:
    """Precision against recall per method, the F1max point marked."""
    fig = Figure(figsize=(6, 5))
    ax = fig.add_subplot()
    for name, curve in curves.items():
        order = np.argsort(curve.recall, kind="stable")
        (line,) = ax.plot(curve.recall[order], curve.precision[order], lw=2, label=f"{name} (F1max {curve.f1max:.3f})")
        best = int(np.argmax(curve.f1))
        ax.plot(curve.recall[best], curve.precision[best], "o", color=line.get_color(), ms=7)
    ax.set(xlim=(0, 1.02), ylim=(0, 1.05), xlabel="Recall", ylabel="Precision", title=f"{title}: precision-recall")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right")
    return _save(fig, path)


def plot_recall_at_n(
    recalls: Mapping[str, np.ndarray], path: str | PathLike[str], title: str = "Place recognition"
) -> Path:
    """Recall@N (N = 1..25) per method."""
    fig = Figure(figsize=(6, 4.5))
    ax = fig.add_subplot()
    for name, recall in recalls.items():
        n = np.arange(1, len(recall) + 1)
        ax.plot(n, recall, marker="o", ms=3, lw=2, label=f"{name} (R@1 {recall[0]:.1f}%)")
    ax.set(xlabel="N (number of top retrieved candidates)", ylabel="Recall@N (%)", title=f"{title}: Recall@N")
    ax.set_xlim(1, max(len(r) for r in recalls.values()))
    ax.set_ylim(0, 101)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    return _save(fig, path)


def plot_trajectories(
    trajectories: Mapping[str, np.ndarray],
    path: str | PathLike[str],
    loops: np.ndarray | None = None,
    loop_positions_from: str | None = None,
    title: str = "Trajectories",
) -> Path:
    """Top view of each (M, 4, 4) or (M, 3) trajectory (sessions, or a ground truth with its revisits);
    ``loops`` (K, 2) frame pairs drawn as segments. A SLAM run's estimates against a ground truth are drawn by
    `odometry.base.trajectory_plot` instead.

    The view is the plane of the two axes of largest spread (x-z for KITTI camera-frame poses).

    The loop segments join the two frames' positions on trajectory ``loop_positions_from`` (default: the last).
    """
    fig = Figure(figsize=(7, 6))
    ax = fig.add_subplot()
    xyz = {name: (t[:, :3, 3] if t.ndim == 3 else t) for name, t in trajectories.items()}
    first = next(iter(xyz.values()))
    u, v = ground_plane_axes(first)
    for name, points in xyz.items():
        style = ROLE_STYLES["ground truth"] if name == "ground truth" else {"lw": 1.6}
        ax.plot(points[:, u], points[:, v], label=name, **style)
    if loops is not None and len(loops):
        points = xyz[loop_positions_from or list(xyz)[-1]]
        loops = np.asarray(loops, dtype=int)
        for k, (a, b) in enumerate(loops):
            label = "revisit" if k == 0 else None
            ax.plot(*points[[a, b]][:, [u, v]].T, color=LOOP_COLOUR, lw=1.0, alpha=0.8, label=label, zorder=4)
        ax.scatter(points[loops[:, 0], u], points[loops[:, 0], v], s=12, color=LOOP_COLOUR, zorder=4)
    ax.plot(first[0, u], first[0, v], label="start", **START_STYLE)
    ax.plot(first[-1, u], first[-1, v], label="end", **END_STYLE)
    ax.set(xlabel=f"{'xyz'[u]} (m)", ylabel=f"{'xyz'[v]} (m)", title=title)
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    return _save(fig, path)


def plot_distance_matrix(
    distances: np.ndarray, path: str | PathLike[str], title: str = "Descriptor distance matrix"
) -> Path:
    """(M, M) descriptor distances between frames: revisits show as dark off-diagonal stripes."""
    fig = Figure(figsize=(6, 5.2))
    ax = fig.add_subplot()
    image = ax.imshow(distances, cmap="viridis", origin="upper", interpolation="nearest")
    fig.colorbar(image, ax=ax, label="descriptor distance")
    ax.set(xlabel="frame (database)", ylabel="frame (query)", title=title)
    return _save(fig, path)


def kmeans_labels(descriptors: np.ndarray, clusters: int = 8, seed: int = 0) -> np.ndarray:
    """k-means cluster of each descriptor (scikit-learn; the paper's clustering figure)."""
    try:
        from sklearn.cluster import KMeans
    except ImportError as err:  # scikit-learn is an evaluation extra
        raise DataError("the clustering figure needs scikit-learn (pip install scikit-learn)") from err
    descriptors = np.asarray(descriptors, dtype=np.float64)
    clusters = min(clusters, len(descriptors))
    return KMeans(n_clusters=clusters, n_init=10, random_state=seed).fit_predict(descriptors)


def plot_clusters(
    positions: np.ndarray,
    labels: np.ndarray,
    path: str | PathLike[str],
    title: str = "k-means clusters of descriptors along the trajectory",
) -> Path:
    """Trajectory coloured by descriptor cluster: similar places should share a colour, revisits included."""
    fig = Figure(figsize=(7, 6))
    ax = fig.add_subplot()
    ax.plot(positions[:, 0], positions[:, 1], color="0.8", lw=1, zorder=1)
    cmap = "tab10" if labels.max() < 10 else "tab20"
    for cluster in np.unique(labels):
        chosen = labels == cluster
        ax.scatter(*positions[chosen, :2].T, s=14, color=_colour(cmap, cluster), label=f"cluster {cluster}", zorder=2)
    ax.set(xlabel="x (m)", ylabel="y (m)", title=title)
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8)
    return _save(fig, path)


def _colour(cmap: str, index: int):
    from matplotlib import colormaps

    return colormaps[cmap](index % colormaps[cmap].N)


def plot_bars(
    values: Mapping[str, float],
    path: str | PathLike[str],
    ylabel: str,
    title: str,
    colours: Mapping[str, str] | None = None,
) -> Path:
    """One bar per method (the comparison report's ATE and timing figures), coloured by ``colours[name]``."""
    fig = Figure(figsize=(7, 4))
    ax = fig.add_subplot()
    names = list(values)
    fill = [(colours or {}).get(n, _colour("tab10", i)) for i, n in enumerate(names)]
    bars = ax.bar(names, [values[n] for n in names], color=fill)
    ax.tick_params(axis="x", labelrotation=15)
    ax.bar_label(bars, fmt="%.3g")
    ax.set(ylabel=ylabel, title=title)
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, path)


__all__ = [
    "kmeans_labels",
    "plot_bars",
    "plot_clusters",
    "plot_distance_matrix",
    "plot_pr_curves",
    "plot_recall_at_n",
    "plot_trajectories",
]
