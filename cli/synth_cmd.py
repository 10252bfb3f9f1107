"""`physlabel synth`: write the synthetic multi-view corpus (parses options only)."""
from __future__ import annotations

import click

from physlabel.cli.common import quiet_option


@click.command("synth")
@click.argument("out", type=click.Path(file_okay=False))
@click.option("--objects", default=24, show_default=True, type=click.IntRange(1, 10_000_000), help="Number of objects to write.")
@click.option("--views", default=8, show_default=True, type=click.IntRange(1, 999), help="Calibrated views per object.")
@click.option("--size", default=256, show_default=True, type=click.IntRange(32), help="Image width and height in pixels.")
@click.option("--seed", default=0, show_default=True, type=click.IntRange(0),
              help="Random seed; the same seed and options give byte-identical files.")
@click.option("--background", default="plain", show_default=True, metavar="plain|gradient|clutter|photo",
              help="Backdrop: near-uniform light, a light gradient, a gradient with soft pale shapes, or "
                   "photo: the object in a room (textured floor and walls, other objects, several lights, "
                   "shadows, blur, noise, JPEG; no alpha, scene depth; the object's depth in gt/depth/).")
@click.option("--preview", is_flag=True, help="Also write OUT/preview.png, a contact sheet of the first objects.")
@quiet_option
def synth(out: str, objects: int, views: int, size: int, seed: int, background: str, preview: bool, quiet: bool) -> None:
    """Write a synthetic object corpus with exact ground truth into OUT.

    Household objects (chairs, tables, stools, shelves, lamps, mugs, bottles, pots,
    planters, boxes, sofas, sponges, vases) of 2-7 parts, each part with a material from
    the material table, are ray-cast from calibrated cameras. Each OUT/<object>/ holds RGBA
    views (alpha = object mask), metric depth (depth/<view>.npy), cameras.json, part-id maps
    (gt/parts/<view>.png), per-part material, Shore hardness and volume (gt/parts.json) and
    meta.json with the mass and the train/validation/test split: the `folder` layout that
    `physlabel ingest OUT WS` reads. A rerun with the same options skips finished objects.
    See docs/synth.md.
    """
    from physlabel.synth import synthesize  # numpy-heavy import only when the command runs

    result = synthesize(out, objects=objects, views=views, size=size, seed=seed,
                        background=background.lower(), preview=preview, progress=not quiet)
    click.echo(f"{result.out}: {result.written} objects written, {result.skipped} already finished"
               + (f"; contact sheet {result.preview}" if result.preview else ""))
