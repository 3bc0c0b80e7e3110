"""``loopclosure-eval``: trajectory error, loop-closure precision/recall, retrieval recall, baselines."""

from __future__ import annotations

import typer

from eval import commands
from loopclosure.cli import ClearErrors, version_option

EXAMPLES = """Examples:

  loopclosure-eval trajectory --gt results/latest/gt_poses_kitti.txt --est results/latest/poses_kitti.txt

  loopclosure-eval loops results/latest --gt-poses results/latest/gt_poses_kitti.txt

  loopclosure-eval report results/latest

  loopclosure-eval recall "sim:campus?sessions=3" --protocol pnv --descriptor scancontext

  loopclosure-eval sim preview "sim:town?seed=1" out/preview
"""

app = typer.Typer(cls=ClearErrors, add_completion=False, no_args_is_help=True, help=__doc__, epilog=EXAMPLES)


@app.callback()
def main(version: bool = version_option("loopclosure-eval")) -> None:
    """Trajectory error, loop-closure precision/recall, retrieval recall, reports, baselines, the simulator."""


# trajectory, loops, recall, report, compare, paper-tables (eval/commands.py).
commands.register(app)


sim_app = typer.Typer(
    cls=ClearErrors, add_completion=False, no_args_is_help=True, help="The LiDAR simulator: export and preview."
)
app.add_typer(sim_app, name="sim")


@sim_app.command("export")
def sim_export(
    uri: str = typer.Argument(..., help="a sequence URI, e.g. sim:town?seed=1&sensor=hdl64"),
    out: str = typer.Argument(..., help="output folder (KITTI odometry layout)"),
    seq: str = typer.Option("00", help="KITTI sequence id to write"),
) -> None:
    """Write a (simulated) sequence in KITTI odometry layout: velodyne/*.bin, calib.txt, times.txt, poses."""
    from odometry.datasets import open_sequence
    from odometry.sim import export_kitti

    folder = export_kitti(open_sequence(uri), out, seq=seq)
    typer.echo(f"wrote {folder}")


@sim_app.command("preview")
def sim_preview(
    uri: str = typer.Argument("sim:town", help="a sim: URI"),
    out_dir: str = typer.Argument(..., help="folder for world.png and scan_XXXXXX.png"),
    frame: int = typer.Option(None, min=0, help="frame to show as range/intensity images (default: a third in)"),
) -> None:
    """Bird's-eye picture of the world with the route and revisits, and one scan as range/intensity images."""
    from odometry.datasets import open_sequence
    from odometry.sim.plots import preview

    for path in preview(open_sequence(uri), out_dir, frame):
        typer.echo(f"wrote {path}")


if __name__ == "__main__":
    app()
