"""`physlabel predict IMAGE... --checkpoint RUN` and `physlabel evaluate`."""
from __future__ import annotations

import json

import click

from physlabel.cli.common import device_option, json_option, quiet_option

preprocess_option = click.option(
    "--preprocess", type=click.Choice(["crop", "pad"]), default="crop", show_default=True,
    help="crop: the centre square, as training sees images (maps NaN outside it); pad: the whole image, "
         "padded to a square with its border colour.")


def _fail_if(failed: int, total: int, what: str) -> None:
    """Exit status 1 when any input failed (each was reported on its own line)."""
    if failed:
        click.echo(f"physlabel: {failed} of {total} {what} failed", err=True)
        raise click.exceptions.Exit(1)


@click.command("predict")
@click.argument("images", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--checkpoint", "run", required=True, type=click.Path(file_okay=False), help="A training run folder (physlabel train --out).")
@click.option("--out", "out_dir", default="predictions", show_default=True, type=click.Path(file_okay=False),
              help="One folder per image (its stem, with parent folders when stems repeat): maps.npz, panel.png, summary.json.")
@preprocess_option
@click.option("--batch-size", type=click.IntRange(1), default=8, show_default=True)
@device_option()
@json_option(help="Print the summaries as JSON.")
@quiet_option
def predict(images, run, out_dir, preprocess, batch_size, device, as_json, quiet):
    """Predict dense friction, Shore hardness, Young's modulus and density maps, the object
    mass and the grasp-force map F_n = m g / (2 mu) for each image (any size; alpha, when
    present, is the foreground). Predictions outside the training ranges are flagged and
    the mass is clamped to its range. An input that fails (unreadable, no object found) is
    reported on its own line, the others go on, and the exit status is 1."""
    from physlabel.predict import predict_images

    results = predict_images(images, run, out_dir, batch_size=batch_size, device=device, progress=not quiet,
                             preprocess=preprocess)
    failed = sum("error" in r for r in results)
    if as_json:
        click.echo(json.dumps(results, indent=2))
        _fail_if(failed, len(results), "inputs")
        return
    for r in results:
        if "error" in r:
            click.echo(f"{r['image']}: error: {r['error']}", err=True)
            continue
        g = r["grasp"]
        force = f"{g['min_grip_force_n']:.2f} N on region {g['best_region']}" if g["best_region"] is not None else "n/a"
        mats = ", ".join(sorted({x["nearest_material"] for x in r["regions"]}))
        click.echo(f"{r['image']}: mass {r['mass_kg']:.3g} kg, materials {mats or '-'}, min grip force {force} -> {r['out']}")
        for warning in r["warnings"]:
            click.echo(f"  warning: {warning}")
    _fail_if(failed, len(results), "inputs")


@click.command("eval")
@click.argument("shards", type=click.Path(file_okay=False))
@click.option("--checkpoint", "run", required=True, type=click.Path(file_okay=False), help="A training run folder.")
@click.option("--split", default="test", show_default=True, help="Shard split to score.")
@click.option("--points", "points", type=click.Path(dir_okay=False), default=None,
              help="CSV of sparse measurements (image,x,y,property,value,scale); see docs/predict.md.")
@preprocess_option
@click.option("--batch-size", type=click.IntRange(1), default=8, show_default=True)
@device_option()
@json_option(help="JSON instead of the markdown tables.")
@click.option("--report", "report_path", type=click.Path(dir_okay=False), default=None,
              help="Also write the JSON report to this file.")
@quiet_option
def evaluate(shards, run, split, points, preprocess, batch_size, device, as_json, report_path, quiet):
    """Score a trained model: ADE, ALDE, APE and MnRE per property over the labelled
    foreground pixels of SHARDS' split that the model sees (pooled, and as a mean of
    per-object means), mass per object in the PhysVGGT report's table layout beside its
    published rows, and optionally sparse real measurements (--points). Exit status 1
    when a row or a measurement could not be scored (each is listed)."""
    from physlabel.evaluate import evaluate_points, evaluate_shards, markdown_table, mass_table, mass_table_json
    from physlabel.fsutil import atomic_write_json
    from physlabel.predict import Predictor

    predictor = Predictor(run, device=device, preprocess=preprocess)
    dense = evaluate_shards(predictor, shards, split, batch_size=batch_size, progress=not quiet)
    report = {"checkpoint": run, "dense": dense, "mass_table": mass_table_json(dense)}
    if points:
        report["points"] = evaluate_points(predictor, points)
    if report_path:
        atomic_write_json(report_path, report)
    if as_json:
        click.echo(json.dumps(report, indent=2))
    else:
        click.echo(markdown_table(report))
        click.echo(mass_table(dense, name=f"this model ({run})"), nl=False)
    problems = [f"{f['object_id']}/{f['view']}: {f['reason']}" for f in dense["failed"]]
    problems += [f"{points}, line {s['line']}: {s['reason']}" for s in (report.get("points") or {}).get("skipped", [])]
    for line in problems:
        click.echo(f"error: {line}", err=True)
    _fail_if(len(problems), dense["views"] + len(dense["failed"]) + (report.get("points") or {}).get("points", 0),
             "rows and measurements")
