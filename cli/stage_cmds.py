"""`physlabel rasterize WS` (the other stages have a module each; `run` is run_cmd.py)."""
from __future__ import annotations

import click

from physlabel.labels import LABEL_SOURCES
from physlabel.physics import YOUNGS_MODES
from physlabel.stages.rasterize import RasterizeConfig, rasterize as rasterize_ws
from physlabel.workspace import Workspace

from physlabel.cli.common import finish, force_option, quiet_option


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
    f = click.option("--license", default=None, metavar="ID",
                     help="License written into the dataset card (an SPDX id such as cc-by-4.0, or other); "
                          "unset by default, and the card says so.")(f)
    f = click.option("--color-column", is_flag=True,
                     help="Add label_color: the labels rendered in material colours, for dataset viewers "
                          "(off by default: one more PNG encode per view).")(f)
    return f


@click.command("rasterize")
@click.argument("ws", type=click.Path(file_okay=False))
@rasterize_options
@click.option("--threads", type=click.IntRange(1), default=None,
              help="Objects painted and encoded at once [default: the CPUs available, at most 8]. "
                   "The shards are the same whatever the count.")
@force_option
@quiet_option
def rasterize(ws, labels, shard_size, youngs, license, color_column, threads, force, quiet):
    """Paint physical values into per-view maps and write Parquet shards to WS/shards/.

    Per part: material-table lookup (density, Poisson ratio, friction), Shore -> Young's
    modulus clipped to the material's range, Lame and bulk moduli. Parts without an
    accepted label are invalid (NaN), never zero. Only missing or stale shards are written.
    """
    config = RasterizeConfig(labels=labels, shard_size=shard_size, youngs=youngs, license=license,
                             color_column=color_column)
    report = rasterize_ws(Workspace.open(ws), config, force=force, progress=not quiet, threads=threads)
    click.echo(f"shards: {Workspace.open(ws).root / 'shards' / 'data'}")
    finish(report)
