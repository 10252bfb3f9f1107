"""`physlabel refine WS`."""
from __future__ import annotations

import click

from physlabel.refine.stage import RefineStage
from physlabel.stages.runner import run_stage
from physlabel.workspace import Workspace

from physlabel.cli.executor_options import executor_kwargs, executor_options
from physlabel.cli.common import FiniteFloatRange, finish, force_option, quiet_option, workers_option
from physlabel.cli.vlm_options import backend_options, pop_vlm_options, vlm_options


@click.command("refine")
@click.argument("ws", type=click.Path(file_okay=False))
@vlm_options
@click.option("--refine-noise", type=FiniteFloatRange(0, 1), default=0.05, show_default=True,
              help="mock: probability that the composite misses a wrong label.")
@click.option("--tile-size", type=click.IntRange(64), default=320, show_default=True, help="Pixels per view tile.")
@click.option("--no-composite", is_flag=True, help="Skip the composite call: correspondence and vote only.")
@click.option("--prompt-version", default="refine_v1", show_default=True, help="Template in prompts/.")
@click.option("--preview", is_flag=True, help="Write objects/<id>/refine/composite.jpg and result.png.")
@force_option
@workers_option
@executor_options
@quiet_option
def refine(ws, refine_noise, tile_size, no_composite, prompt_version, preview, force, workers,
           executor, ray_address, cpus_per_worker, gpus_per_worker, quiet, **opts):
    """Give each physical part one material in all views.

    Groups (view, part) pairs into tracks (geometrically with depth and cameras, else by
    appearance), asks the model to correct inconsistent parts on a composite of all views,
    then takes a majority vote per track. Single-view objects and parts seen once keep
    their raw labels, marked as not refined. An object whose composite call fails on the
    server keeps the vote's labels, is counted as incomplete and is asked again next run.
    """
    workspace = Workspace.open(ws)
    vlm = pop_vlm_options(opts)
    backend = vlm["backend"]
    options = backend_options(**vlm, table=workspace.materials)
    if backend == "mock":
        options["refine_noise"] = refine_noise
        click.echo("refine: mock backend - corrections come from ground truth, not a model", err=True)
    stage = RefineStage(backend=backend, backend_options=options, tile_size=tile_size, composite=not no_composite,
                        prompt_version=prompt_version, preview=preview)
    report = run_stage(workspace, stage, force=force, workers=workers, progress=not quiet,
                       **executor_kwargs(executor, ray_address, cpus_per_worker, gpus_per_worker))
    summary = workspace.read_report("refine") or {}
    composite = summary.get("composite", {})
    if composite:
        failures = "; ".join(f"{n}x {r}" for r, n in summary.get("composite_failures", {}).items())
        click.echo(f"composite calls: {composite}; corrections {summary.get('corrections', 0)}"
                   + (f"\n  composite failures (vote labels kept): {failures}" if failures else ""))
    finish(report)
