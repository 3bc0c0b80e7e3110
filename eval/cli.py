"""``loopclosure-eval``: trajectory error, loop-closure precision/recall, retrieval recall, baselines."""

from __future__ import annotations

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__)


@app.callback()
def main() -> None:
    """Keeps typer in command-group mode whatever the number of commands."""


if __name__ == "__main__":
    app()
