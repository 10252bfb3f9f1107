"""Options and output shared by the stage commands."""
from __future__ import annotations

import click

from physlabel.stages.runner import StageReport

force_option = click.option("--force", is_flag=True, help="Redo objects that are already finished.")
workers_option = click.option("--workers", type=click.IntRange(1), default=1, show_default=True,
                              help="Objects processed in parallel (local process pool).")
quiet_option = click.option("-q", "--quiet", is_flag=True, help="No progress bar.")


def print_report(report: StageReport) -> None:
    click.echo(report.summary())
