"""`physlabel ingest SRC WS`."""
from __future__ import annotations

import click

from physlabel.ingest import LAYOUTS, ingest as ingest_source

from physlabel.cli.common import finish, force_option, quiet_option, workers_option


@click.command("ingest")
@click.argument("src", type=click.Path(file_okay=False))
@click.argument("ws", type=click.Path(file_okay=False))
@click.option("--layout", type=click.Choice(LAYOUTS), default="auto", show_default=True,
              help="Source layout (docs/layouts.md); auto detects it.")
@click.option("--views", type=click.IntRange(1), default=None, help="Keep N views per object, evenly spaced.")
@click.option("--materials", "materials", type=click.Path(dir_okay=False), default=None,
              help="Material table (TOML) replacing or extending the bundled one; stored in the workspace.")
@click.option("--listings", type=click.Path(file_okay=False), default=None,
              help="ABO only: folder of abo-listings listings_*.json.gz for mass (default SRC/listings/metadata).")
@click.option("--holdout", type=click.Path(exists=True), default=None,
              help="An ABO-500 folder (or its splits.json): its test items (matched by ABO item id) go to the "
                   "test split, never train or validation. An ABO-500 source holds its own test list out.")
@force_option
@workers_option
@quiet_option
def ingest(src, ws, layout, views, materials, listings, holdout, force, workers, quiet):
    """Build workspace WS from SRC (a generic folder, ABO renders or ABO-500 scenes).

    Images, masks, depth, cameras, mass, split and ground truth are copied into WS;
    bad views and objects are recorded with their reason and the rest goes on.
    Rerunning skips objects already ingested.
    """
    finish(ingest_source(src, ws, layout=layout, views=views, force=force, workers=workers,
                               materials=materials, listings=listings, holdout=holdout, progress=not quiet))
