"""The per-workspace pipeline stages: segment, query, refine, rasterize, and run (all)."""
from __future__ import annotations

import click

from physlabel.labels import LABEL_SOURCES
from physlabel.physics import YOUNGS_MODES
from physlabel.stages.rasterize import RasterizeConfig, rasterize as rasterize_ws
from physlabel.workspace import Workspace

from physlabel.cli.common import force_option, print_report, quiet_option
from physlabel.cli.vlm_options import VLM_OPTION_NAMES, vlm_options


def rasterize_options(f):
    f = click.option("--labels", type=click.Choice(LABEL_SOURCES), default="auto", show_default=True,
                     help="Label source: refined labels when present else accepted raw answers (auto), "
                          "or the source's ground truth (gt).")(f)
    f = click.option("--shard-size", type=click.IntRange(1), default=1000, show_default=True,
                     help="Rows (views) per Parquet file.")(f)
    f = click.option("--youngs", type=click.Choice(YOUNGS_MODES), default="report", show_default=True,
                     help="Young's modulus: report = from the Shore reading, clipped to the material's E range, "
                          "for every material (the PhysVGGT report); table = the material table's e_from per "
                          "material (typical E for metals, glass, ceramic, stone, wood, paper). docs/physics.md")(f)
    return f


@click.command("rasterize")
@click.argument("ws", type=click.Path(file_okay=False))
@rasterize_options
@force_option
@quiet_option
def rasterize(ws, labels, shard_size, youngs, force, quiet):
    """Paint physical values into per-view maps and write Parquet shards to WS/shards/.

    Per part: material-table lookup (density, Poisson ratio, friction), Shore -> Young's
    modulus clipped to the material's range, Lame and bulk moduli. Parts without an
    accepted label are invalid (NaN), never zero. Only missing or stale shards are written.
    """
    report = rasterize_ws(Workspace.open(ws), RasterizeConfig(labels=labels, shard_size=shard_size, youngs=youngs),
                          force=force, progress=not quiet)
    print_report(report)
    click.echo(f"shards: {Workspace.open(ws).root / 'shards' / 'data'}")


PIPELINE = ("segment", "query", "refine", "rasterize")


@click.command("run")
@click.argument("ws", type=click.Path(file_okay=False))
@vlm_options
@force_option
@quiet_option
@click.pass_context
def run(ctx, ws, force, quiet, **vlm):
    """Run segment, query, refine and rasterize in order.

    The model options below go to query and refine; the other stages use their defaults
    (run them one by one for other options). Each stage skips what is finished, so `run`
    also resumes an interrupted pipeline.
    """
    from physlabel.errors import UserError

    group = ctx.parent.command
    missing = [name for name in PIPELINE if group.get_command(ctx, name) is None]
    if missing:
        raise UserError(f"this build has no {', '.join(missing)} stage; run the available stages one by one")
    Workspace.open(ws)
    model_args: list[str] = []
    for name in VLM_OPTION_NAMES:  # forwarded to query and refine
        value = vlm[name]
        if value is not None:
            model_args += [f"--{name.replace('_', '-')}", str(value)]
    for name in PIPELINE:
        command = group.get_command(ctx, name)
        args = [ws] + (model_args if name in ("query", "refine") else []) + (["--force"] if force else []) \
            + (["-q"] if quiet else [])
        command.main(args=args, prog_name=f"physlabel {name}", standalone_mode=False)
