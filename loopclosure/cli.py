"""``loopclosure``: SLAM with loop closure, sequence info, training and map tools."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from loopclosure.errors import LoopClosureError

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__)


@app.callback()
def main() -> None:
    """Keeps typer in command-group mode whatever the number of commands."""


console = Console()


def fail(err: LoopClosureError) -> None:
    console.print(f"[bold red]error:[/] {err}")
    raise typer.Exit(2)


@app.command()
def info(
    uri: str = typer.Argument(..., help="sequence URI, e.g. kitti:/data/kitti?seq=00 or sim:town"),
    max_frames: int = typer.Option(None, help="read at most this many frames, spread over the sequence"),
) -> None:
    """Print a summary table of a sequence."""
    from loopclosure.progress import progress_bar
    from odometry.datasets import open_sequence
    from odometry.summary import summarize

    try:
        sequence = open_sequence(uri)
        total = len(sequence) if max_frames is None else min(max_frames, len(sequence))
        with progress_bar(transient=True) as bar:
            task = bar.add_task("reading", total=total, unit="frames")
            summary = summarize(sequence, max_frames, progress=lambda: bar.advance(task))
    except LoopClosureError as err:
        fail(err)
    table = Table(title=f"{uri}", show_header=False)
    for key, value in summary.rows():
        table.add_row(key, value)
    console.print(table)


@app.command()
def train(
    config: Path = typer.Argument(..., help="training YAML, e.g. loopclosure/configs/train_sim_multisensor.yaml"),
    epochs: int = typer.Option(None, help="override the config's epoch count"),
) -> None:
    """Train MinkUNeXt-SI (resumes from OUT_DIR/last.pt). Multi-GPU/CPU: torchrun -m loopclosure.training."""
    from loopclosure.training.trainer import train as run_training

    try:
        results = run_training(str(config), epochs=epochs)
    except LoopClosureError as err:
        fail(err)
    if results:
        console.print(f"trained {len(results)} epoch(s); last loss {results[-1].loss:.4f}")


if __name__ == "__main__":
    app()
