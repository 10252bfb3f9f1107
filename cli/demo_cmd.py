"""`physlabel demo OUT`."""
from __future__ import annotations

import click

from physlabel.cli.common import FiniteFloatRange, quiet_option


@click.command("demo")
@click.argument("out", type=click.Path(file_okay=False), default="demo", required=False)
@click.option("--objects", type=click.IntRange(2), default=24, show_default=True)
@click.option("--views", type=click.IntRange(1), default=8, show_default=True)
@click.option("--size", type=click.IntRange(32), default=256, show_default=True, help="Image side of the synthetic views.")
@click.option("--noise", type=FiniteFloatRange(0, 1), default=0.3, show_default=True, help="Mock VLM's wrong-material rate.")
@click.option("--epochs", type=click.IntRange(1), default=6, show_default=True)
@click.option("--crop", type=click.IntRange(14), default=112, show_default=True, help="Training resolution (multiple of 14).")
@click.option("--lr", type=FiniteFloatRange(min=0, min_open=True), default=None,
              help="Training learning rate [the demo's default].")
@click.option("--seed", type=click.IntRange(0), default=0, show_default=True)
@quiet_option
def demo(out, objects, views, size, noise, epochs, crop, lr, seed, quiet):
    """Run the whole system on synthetic data and write OUT/report.html.

    synth -> ingest -> segment -> query (mock VLM) -> refine -> rasterize -> train (tiny)
    -> eval -> predict. Needs no download; about 5 minutes on 2 CPU cores. Rerunning
    reuses finished steps.
    """
    from physlabel.demo import DemoConfig, run_demo

    cfg = DemoConfig(objects=objects, views=views, size=size, noise=noise, epochs=epochs, crop=crop, seed=seed,
                     **({"lr": lr} if lr else {}))
    report = run_demo(out, cfg, echo=click.echo, progress=not quiet)
    click.echo(f"report: {report.resolve()}")
