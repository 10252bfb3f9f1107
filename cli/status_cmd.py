"""`physlabel status WS`."""
from __future__ import annotations

import json

import click

from physlabel.status import workspace_status
from physlabel.workspace import Workspace


@click.command("status")
@click.argument("ws", type=click.Path(file_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@click.option("--reasons", type=click.IntRange(0), default=5, show_default=True,
              help="Failure reasons listed per stage.")
def status(ws, as_json, reasons):
    """Per stage: objects done, failed (with reason) and pending."""
    result = workspace_status(Workspace.open(ws))
    if as_json:
        click.echo(json.dumps(result, indent=2))
        return
    click.echo(f"workspace {ws}: {result['objects']} objects ingested")
    for stage, s in result["stages"].items():
        click.echo(f"  {stage:<10} {s['done']:>6} done  {s['failed']:>5} failed  {s['pending']:>6} pending")
        for object_id, reason in list(s["failures"].items())[:reasons]:
            click.echo(f"      {object_id}: {reason}")
        if s["view_failures"]:
            click.echo(f"      ({s['view_failures']} views failed inside finished objects)")
