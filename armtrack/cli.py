"""The ``armtrack`` command line: one Typer app, one module per command group.

Each module in :data:`COMMAND_MODULES` exposes ``register(app)``, which adds its commands (or a
sub-app) to the main app. Heavy imports (torch, open3d, OpenCV) happen inside the commands, so
``armtrack --help`` answers at once. Progress bars and pretty output live here, never in the
library code.
"""

from __future__ import annotations

import importlib
import logging

import typer

__all__ = ["COMMAND_MODULES", "app", "main"]

#: Modules that add commands to ``armtrack``; each has ``register(app: typer.Typer) -> None``.
COMMAND_MODULES = (
    "armtrack.limits.cli",
    "armtrack.tracker.cli.render",
    "armtrack.tracker.cli.stereo",
    "armtrack.tracker.cli.demo",
    "armtrack.tracker.cli.track",
    "armtrack.tracker.cli.batch",
    "armtrack.tracker.cli.serve",
    "armtrack.tracker.cli.calib",
    "armtrack.tracker.cli.export",
    "armtrack.tracker.cli.view",
)

app = typer.Typer(
    name="armtrack",
    help="Joint limits from motion capture and a stereo arm tracker that uses them.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root(
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Log progress details."),
) -> None:
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )


for _name in COMMAND_MODULES:
    importlib.import_module(_name).register(app)


def main() -> None:
    """Console-script entry point."""
    app()
