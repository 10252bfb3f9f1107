"""`physlabel predict IMAGE... --checkpoint RUN` and `physlabel evaluate`."""
from __future__ import annotations

import json

import click

from physlabel.cli.common import quiet_option


@click.command("predict")
@click.argument("images", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--checkpoint", "run", required=True, type=click.Path(file_okay=False), help="A training run folder (physlabel train --out).")
@click.option("--out", "out_dir", default="predictions", show_default=True, type=click.Path(file_okay=False),
              help="One folder per image: maps.npz, panel.png, summary.json.")
@click.option("--batch-size", type=click.IntRange(1), default=8, show_default=True)
@click.option("--device", default="auto", show_default=True, help="auto (cuda when present), cpu, cuda:0, ...")
@click.option("--json", "as_json", is_flag=True, help="Print the summaries as JSON.")
@quiet_option
def predict(images, run, out_dir, batch_size, device, as_json, quiet):
    """Predict dense friction, Shore hardness, Young's modulus and density maps, the object
    mass and the grasp-force map F_n = m g / (2 mu) for each image (any size; alpha, when
    present, is the foreground). Unreadable files are reported and the others go on."""
    from physlabel.predict import predict_images

    results = predict_images(images, run, out_dir, batch_size=batch_size, device=device, progress=not quiet)
    if as_json:
        click.echo(json.dumps(results, indent=2))
        return
    for r in results:
        if "error" in r:
            click.echo(f"{r['image']}: error: {r['error']}", err=True)
            continue
        g = r["grasp"]
        force = f"{g['min_grip_force_n']:.2f} N on region {g['best_region']}" if g["best_region"] is not None else "n/a"
        mats = ", ".join(sorted({x["nearest_material"] for x in r["regions"]}))
        click.echo(f"{r['image']}: mass {r['mass_kg']:.3g} kg, materials {mats or '-'}, min grip force {force} -> {r['out']}")


@click.command("eval")
@click.argument("shards", type=click.Path(file_okay=False))
@click.option("--checkpoint", "run", required=True, type=click.Path(file_okay=False), help="A training run folder.")
@click.option("--split", default="test", show_default=True, help="Shard split to score.")
@click.option("--points", "points", type=click.Path(dir_okay=False), default=None,
              help="CSV of sparse measurements (image,x,y,property,value,scale); see docs/evaluate.md.")
@click.option("--batch-size", type=click.IntRange(1), default=8, show_default=True)
@click.option("--device", default="auto", show_default=True)
@click.option("--json", "as_json", is_flag=True, help="JSON instead of the markdown table.")
@click.option("--report", "report_path", type=click.Path(dir_okay=False), default=None,
              help="Also write the JSON report to this file.")
@quiet_option
def evaluate(shards, run, split, points, batch_size, device, as_json, report_path, quiet):
    """Score a trained model: ADE, ALDE, APE and MnRE per property over the valid foreground
    pixels of SHARDS' split (pooled, and as a mean of per-object means), mass per object,
    and optionally sparse real measurements (--points)."""
    from physlabel.evaluate import evaluate_points, evaluate_shards, markdown_table
    from physlabel.fsutil import atomic_write_json
    from physlabel.predict import Predictor

    predictor = Predictor(run, device=device)
    report = {"checkpoint": run, "dense": evaluate_shards(predictor, shards, split, batch_size=batch_size, progress=not quiet)}
    if points:
        report["points"] = evaluate_points(predictor, points)
    if report_path:
        atomic_write_json(report_path, report)
    click.echo(json.dumps(report, indent=2) if as_json else markdown_table(report), nl=not as_json)
