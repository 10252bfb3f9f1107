"""`physlabel status WS`."""
from __future__ import annotations

import json

import click

from physlabel.status import BLOCKED, DONE, FAILED, INCOMPLETE, PENDING, STALE, workspace_status
from physlabel.workspace import Workspace

from physlabel.cli.common import json_option


@click.command("status")
@click.argument("ws", type=click.Path(file_okay=False))
@json_option()
@click.option("--reasons", type=click.IntRange(0), default=5, show_default=True,
              help="Objects listed per state with their reason (failed, stale, incomplete, blocked).")
def status(ws, as_json, reasons):
    """Per stage: objects done, stale (and what changed), failed (why), incomplete,
    blocked (by which stage) and pending; who holds the workspace lock; the pipeline
    configuration of the last `physlabel run`."""
    result = workspace_status(Workspace.open(ws))
    if as_json:
        click.echo(json.dumps(result, indent=2))
        return
    click.echo(f"workspace {ws}: {result['objects']} objects ingested")
    if result["lock"]:
        click.echo(f"  in use by {result['lock']}")
    for stage, s in result["stages"].items():
        shown = "  ".join(f"{s[state]:>5} {state}" for state in (DONE, STALE, FAILED, INCOMPLETE, BLOCKED, PENDING)
                          if s[state] or state in (DONE, FAILED, PENDING))
        click.echo(f"  {stage:<10} {shown}")
        listed = [(FAILED, s["failures"])] + [(state, s["details"].get(state, {})) for state in (STALE, INCOMPLETE, BLOCKED)]
        for state, entries in listed:
            for object_id, reason in list(entries.items())[:reasons]:
                click.echo(f"      {state} {object_id}: {reason}")
            if len(entries) > reasons:
                click.echo(f"      ... {len(entries) - reasons} more {state}")
        if s["view_failures"]:
            click.echo(f"      ({s['view_failures']} views failed inside finished objects)")
    human = result["human"]
    if human["corrections"]:
        click.echo(f"  {'human':<10} {human['current']:>5} corrections in force ({human['objects']} objects)"
                   + (f"  {human['stale']:>5} stale" if human["stale"] else ""))
        for object_id, reason in list(human["stale_details"].items())[:reasons]:
            click.echo(f"      stale {object_id}: {reason}")
        if len(human["stale_details"]) > reasons:
            click.echo(f"      ... {len(human['stale_details']) - reasons} more stale")
    if result["pipeline"]:
        p = result["pipeline"]
        click.echo(f"pipeline configuration (physlabel run, {p.get('written', '?')}"
                   + (f", from {p['config_file']}" if p.get("config_file") else "") + "):")
        for stage, options in p.get("stages", {}).items():
            set_options = ", ".join(f"{k}={v}" for k, v in options.items() if v not in (None, False))
            click.echo(f"  {stage:<10} {set_options}")
