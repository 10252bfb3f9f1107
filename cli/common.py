"""Options and output shared by the commands: defined once here, so every command checks
and names them the same way."""
from __future__ import annotations

import math

import click

from physlabel.stages.report import StageReport


class FiniteFloatRange(click.FloatRange):
    """click's FloatRange, refusing nan and inf too (they pass its comparisons, and a NaN
    learning rate or threshold only fails deep inside a run, or in the JSON it writes)."""

    def convert(self, value, param, ctx):
        rv = super().convert(value, param, ctx)
        if not math.isfinite(rv):
            self.fail(f"{value!r} is not a finite number.", param, ctx)
        return rv


force_option = click.option("--force", is_flag=True, help="Redo objects that are already finished.")
workers_option = click.option("--workers", type=click.IntRange(1), default=1, show_default=True,
                              help="Worker processes (local), or Ray actors with --executor ray. Stages that wait "
                                   "on a model server (query, refine) also run several objects on threads in each.")
quiet_option = click.option("-q", "--quiet", is_flag=True, help="No progress bar.")


def json_option(help: str = "Machine-readable output."):
    return click.option("--json", "as_json", is_flag=True, help=help)


def device_option(default: str | None = "auto", help: str = "Torch device: auto (cuda when present), cpu, cuda, cuda:N."):
    return click.option("--device", default=default, show_default=default is not None, help=help)


def print_report(report: StageReport) -> None:
    click.echo(report.summary())


def finish(report: StageReport) -> None:
    """Print the stage's summary and end with its exit status: non-zero when objects failed
    on an outside service or a bug (bad input alone is recorded and exits 0)."""
    print_report(report)
    if report.exit_code:
        raise click.exceptions.Exit(report.exit_code)
