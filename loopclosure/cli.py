"""``loopclosure``: LiDAR SLAM with loop closure, sequence info, relocalisation, saved maps and training."""

from __future__ import annotations

import signal
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table
from typer.core import TyperGroup

from loopclosure import __version__
from odometry.base.errors import LoopClosureError

EXAMPLES = """Examples:

  loopclosure slam                                      # the simulated town (VLP-16), outputs in results/latest/

  loopclosure slam "kitti:/data/kitti?seq=00" --descriptor scancontext --out results/kitti00

  loopclosure info "nclt:/data/nclt/2012-01-15"

  loopclosure dump-config slam.yaml && loopclosure slam "sim:town" --config slam.yaml

  loopclosure localize results/latest/map.lcmap "sim:campus?sessions=2&session=1"
"""

console = Console()


class ClearErrors(TyperGroup):
    """A command group whose commands end on bad input with one clear line and exit status 2, no traceback:
    the library's `LoopClosureError`s, and the `OSError` of a file a command reads or writes (a commands's own
    ``try`` may say more, such as where the outputs are)."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except LoopClosureError as err:
            fail(err)
        except OSError as err:
            console.print(f"[bold red]error:[/] {err.filename}: {err.strerror}" if err.filename else f"error: {err}")
            raise typer.Exit(2) from None


def positive(value: float | None) -> float | None:
    """Option callback: a number that must be above zero (a radius, a rate)."""
    if value is not None and not value > 0:
        raise typer.BadParameter(f"must be above 0, got {value}")
    return value


app = typer.Typer(cls=ClearErrors, add_completion=False, no_args_is_help=True, help=__doc__, epilog=EXAMPLES)

#: The demo: the simulated town through a VLP-16, whose sweeps render and register fast enough for the whole
#: 1.2 km drive (revisits included) to run in minutes on a laptop-class CPU. (``sim:town`` alone is an HDL-64E.)
DEMO_URI = "sim:town?sensor=vlp16"


def version_option(program: str):
    """A ``--version`` option that prints ``program`` and the library's version, then exits."""

    def show(value: bool) -> None:
        if value:
            typer.echo(f"{program} {__version__}")
            raise typer.Exit()

    return typer.Option(False, "--version", callback=show, is_eager=True, help="print the version and exit")


@app.callback()
def main(version: bool = version_option("loopclosure")) -> None:
    """LiDAR SLAM with loop closure, sequence info, relocalisation, saved maps and training."""


def fail(err: LoopClosureError, out: list[Path] | None = None) -> None:
    """A clear error (exit status 2); ``out``: the outputs folder of a run that had started, which holds the
    outputs of the frames processed before the error."""
    console.print(f"[bold red]error:[/] {err}")
    if out:
        console.print(f"the outputs of the frames processed before it are in {out[0]}/")
    raise typer.Exit(2)


def stopped(err: KeyboardInterrupt, out: list[Path]) -> None:
    """A run stopped by Ctrl-C, SIGTERM or SIGHUP: where its outputs are; the exit status of that signal."""
    from odometry.base.processes import stopped_by

    name = stopped_by(err)
    where = f": the outputs of the frames processed so far are in {out[0]}/" if out else ""
    console.print(f"[bold yellow]stopped by {name}[/]{where}")
    raise typer.Exit(128 + signal.Signals[name].value)


#: The --overwrite option of the commands that write an outputs folder.
OVERWRITE = typer.Option(
    False, "--overwrite", help="replace the outputs of an earlier run in --out (its files only; others stay)"
)


@app.command()
def info(
    uri: str = typer.Argument(..., help="sequence URI, e.g. kitti:/data/kitti?seq=00 or sim:town"),
    max_frames: int = typer.Option(None, min=1, help="read at most this many frames, spread over the sequence"),
) -> None:
    """Print a summary table of a sequence."""
    from odometry.base.progress import progress_bar
    from odometry.datasets import open_sequence
    from odometry.frame import frames_to_read
    from odometry.summary import summarize

    try:
        sequence = open_sequence(uri)
        total = frames_to_read(sequence, max_frames)
        with progress_bar(transient=True) as bar:
            task = bar.add_task("reading", total=total, unit="frames")
            summary = summarize(sequence, max_frames, progress=lambda: bar.advance(task))
    except LoopClosureError as err:
        fail(err)
    table = Table(title=f"{uri}", show_header=False)
    for key, value in summary.rows():
        table.add_row(key, value)
    console.print(table)


def _slam_config(path: Path | None):
    from loopclosure.slam import SlamConfig

    return SlamConfig() if path is None else SlamConfig.from_yaml(path)


@app.command(epilog='Example: loopclosure slam "kitti:/data/kitti?seq=00" --descriptor minkunext-si --weights model.pt')
def slam(
    uri: str = typer.Argument(
        DEMO_URI, help="sequence URI; default: the built-in simulated town seen by a VLP-16 (fast to render)"
    ),
    out: Path = typer.Option(
        None, "--out", help="outputs folder; default: a new results/<date>_<time>, linked as results/latest"
    ),
    descriptor: str = typer.Option(
        None,
        help="scancontext or minkunext-si (default: scancontext; the shipped MinkUNeXt-SI weights retrieve worse)",
    ),
    weights: Path = typer.Option(None, help="MinkUNeXt-SI checkpoint"),
    config: Path = typer.Option(None, "--config", help="YAML config (see dump-config)"),
    max_frames: int = typer.Option(None, min=1, help="process only the first N frames"),
    overwrite: bool = OVERWRITE,
) -> None:
    """Run LiDAR SLAM with loop closure and write poses, loops, pose graph, map and summary.

    The outputs folder is checked before the first frame; during the run the poses, loops and summary are
    flushed to it (output.flush_every_s); Ctrl-C or SIGTERM stops the run with the outputs of the frames done.
    """
    from loopclosure.slam import run_slam
    from loopclosure.slam.descriptors import slam_descriptor
    from loopclosure.slam.summary import summary_rows
    from odometry.datasets import open_sequence

    folder: list[Path] = []
    try:
        cfg = _slam_config(config)
        sequence = open_sequence(uri)
        chosen = slam_descriptor(descriptor, weights, sequence.sensor)

        def started(path: Path) -> None:
            folder.append(path)
            console.print(f"SLAM on [bold]{uri}[/] with {chosen.name}; outputs in {path}/")

        result = run_slam(
            sequence, cfg, out, descriptor=chosen, max_frames=max_frames, overwrite=overwrite, started=started
        )
    except LoopClosureError as err:
        fail(err, folder)
    except KeyboardInterrupt as err:
        stopped(err, folder)
    table = Table(title=f"SLAM: {uri}", show_header=False)
    for key, value in summary_rows(result.summary):
        table.add_row(key, value)
    console.print(table)


@app.command("dump-config")
def dump_config(path: Path = typer.Argument(None, help="YAML file to write; default: print it")) -> None:
    """Write the full default SLAM configuration as YAML (every option with its default)."""
    from loopclosure.slam import SlamConfig
    from odometry.base.files import atomic_write

    text = SlamConfig().to_yaml()
    if path is None:
        typer.echo(text, nl=False)
        return
    with atomic_write(path) as handle:
        handle.write(text)
    console.print(f"wrote {path}")


@app.command()
def localize(
    map_file: Path = typer.Argument(..., metavar="MAP", help="map file saved by `loopclosure slam` (map.lcmap)"),
    uri: str = typer.Argument(..., help="sequence URI to relocalise"),
    out: Path = typer.Option(
        None, "--out", help="outputs folder; default: a new results/localize/<date>_<time>, linked as latest"
    ),
    config: Path = typer.Option(None, "--config", help="YAML config (front end settings are used)"),
    max_frames: int = typer.Option(None, min=1, help="process only the first N frames"),
    overwrite: bool = OVERWRITE,
) -> None:
    """Relocalise a new sequence against a saved map; prints one row per keyframe attempt, writes poses."""
    from loopclosure.slam import run_localize

    folder: list[Path] = []
    try:
        cfg = _slam_config(config)
        result = run_localize(
            map_file, uri, cfg, out, max_frames=max_frames, overwrite=overwrite, started=folder.append
        )
    except LoopClosureError as err:
        fail(err, folder)
    except KeyboardInterrupt as err:
        stopped(err, folder)
    table = Table(title=f"localize {uri} in {map_file}")
    for column in ("frame", "found", "map keyframe", "rmse (m)", "inliers", "x", "y", "z"):
        table.add_column(column)
    for frame, found in result.attempts:
        if found is None:
            table.add_row(str(frame), "[red]no[/]", "", "", "", "", "", "")
        else:
            x, y, z = found.pose[:3, 3]
            table.add_row(
                str(frame),
                "[green]yes[/]",
                str(found.match_id),
                f"{found.rmse:.3f}",
                f"{found.inlier_ratio:.2f}",
                f"{x:.2f}",
                f"{y:.2f}",
                f"{z:.2f}",
            )
    console.print(table)
    done = f"{result.successes} of {len(result.attempts)} keyframes localised"
    console.print(f"{done}; poses in {result.out_dir}/poses_tum.txt")


@app.command()
def train(
    config: Path = typer.Argument(..., help="training YAML, e.g. loopclosure/configs/train_sim_multisensor.yaml"),
    epochs: int = typer.Option(None, min=1, help="override the config's epoch count"),
) -> None:
    """Train MinkUNeXt-SI (resumes from OUT_DIR/last.pt). Multi-GPU/CPU: torchrun -m loopclosure.training."""
    from loopclosure.training.runner import train as train_from_config

    try:
        results = train_from_config(str(config), epochs=epochs)
    except LoopClosureError as err:
        fail(err)
    if results:
        console.print(f"trained {len(results)} epoch(s); last loss {results[-1].loss:.4f}")


@app.command("export-weights")
def export_weights(
    checkpoint: Path = typer.Argument(..., help="a training run's state, OUT_DIR/last.pt (or a copy of it)"),
    out: Path = typer.Argument(..., help="descriptor weights to write"),
    loop_threshold: bool = typer.Option(
        True, help="calibrate the loop threshold on the run's validation scans, as final.pt's (builds its scan sets)"
    ),
) -> None:
    """Descriptor weights from a training state: an epoch other than the last, or a stopped run."""
    from loopclosure.training.export import export_weights as export

    try:
        threshold = export(checkpoint, out, loop_threshold=loop_threshold)
    except LoopClosureError as err:
        fail(err)
    note = "no loop threshold" if threshold is None else f"loop threshold {threshold:.3f}"
    console.print(f"wrote {out} ({note})")


map_app = typer.Typer(cls=ClearErrors, add_completion=False, no_args_is_help=True, help="Saved keyframe maps.")
app.add_typer(map_app, name="map")


@map_app.command("info")
def map_info(map_file: Path = typer.Argument(..., metavar="MAP", help="map file (map.lcmap)")) -> None:
    """Keyframes, sessions, loops and descriptor of a saved map."""
    from loopclosure.closer import LoopCloser

    try:
        closer = LoopCloser.load(map_file)
    except LoopClosureError as err:
        fail(err)
    table = Table(title=str(map_file), show_header=False)
    sessions = sorted({k.session for k in closer.keyframes.values()})
    table.add_row("descriptor", closer.descriptor.name)
    table.add_row("keyframes", str(len(closer.keyframes)))
    table.add_row("sessions", str(len(sessions)))
    table.add_row("loops accepted", str(sum(c.accepted for c in closer.constraints)))
    console.print(table)


@map_app.command("merge")
def map_merge(
    first: Path = typer.Argument(..., help="the map to merge into"),
    second: Path = typer.Argument(..., help="the session to merge in"),
    out: Path = typer.Option(..., "--out", help="merged map file to write"),
) -> None:
    """Merge a second session's map into the first (inter-session loops anchor it) and save the result."""
    from loopclosure.closer import LoopCloser
    from loopclosure.merge import merge_maps
    from loopclosure.slam.run_folder import prepare_output_file

    try:
        sizes = [path.stat().st_size for path in (first, second) if path.is_file()]
        prepare_output_file(out, 2 * sum(sizes))  # before the merge: the new map is about both together
        merged = LoopCloser.load(first)
        links = merge_maps(merged, LoopCloser.load(second))
        merged.save(out)
    except LoopClosureError as err:
        fail(err)
    console.print(f"merged {second} into {first}: {len(links)} inter-session loops; wrote {out}")


if __name__ == "__main__":
    app()
