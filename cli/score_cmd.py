"""`physlabel score WS`."""
from __future__ import annotations

import json

import click

from physlabel.score import score as score_ws
from physlabel.workspace import Workspace

from physlabel.cli.common import json_option


def _fmt(value) -> str:
    return "-" if value is None else f"{value:.4g}" if isinstance(value, float) else str(value)


@click.command("score")
@click.argument("ws", type=click.Path(file_okay=False))
@json_option(help="Machine-readable output (keys: docs/scoring.md).")
def score(ws, as_json):
    """Score the workspace against its ground truth: segmentation, raw and refined
    material accuracy, and per-property errors (ADE, ALDE, APE, MnRE) of the shards."""
    result = score_ws(Workspace.open(ws))
    if as_json:
        click.echo(json.dumps(result, indent=2))
        return
    for section, body in result.items():
        if body is None:
            click.echo(f"{section}: not available yet")
            continue
        click.echo(f"{section}:")
        if section == "maps":
            click.echo(f"  {'property':<15} {'ADE':>10} {'ALDE':>8} {'APE':>8} {'MnRE':>6}  (coverage {body['coverage']:.3f})")
            for prop, m in body["properties"].items():
                click.echo(f"  {prop:<15} {_fmt(m['ADE']):>10} {_fmt(m['ALDE']):>8} {_fmt(m['APE']):>8} {_fmt(m['MnRE']):>6}")
        else:
            for key, value in body.items():
                if isinstance(value, dict):
                    value = ", ".join(f"{k}={_fmt(v)}" for k, v in value.items())
                click.echo(f"  {key}: {_fmt(value) if not isinstance(value, str) else value}")
