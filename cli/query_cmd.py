"""`physlabel query WS`."""
from __future__ import annotations

import click

from physlabel.errors import UserError
from physlabel.query.stage import QueryStage
from physlabel.stages.executors import usable_cpus
from physlabel.stages.runner import run_stage
from physlabel.workspace import Workspace

from physlabel.cli.executor_options import executor_kwargs, executor_options
from physlabel.cli.common import FiniteFloatRange, finish, force_option, quiet_option, workers_option
from physlabel.cli.vlm_options import backend_options, pop_vlm_options, vlm_options


@click.command("query")
@click.argument("ws", type=click.Path(file_okay=False))
@vlm_options
@click.option("--min-confidence", type=FiniteFloatRange(0, 1), default=0.5, show_default=True,
              help="Answers below this confidence are kept as low_confidence and not used downstream.")
@click.option("--panel-size", type=click.IntRange(32, 4096), default=336, show_default=True,
              help="Pixels per panel side (a VLM takes a few hundred; at most 4096).")
@click.option("--panel-format", type=click.Choice(["jpeg", "png"]), default="jpeg", show_default=True)
@click.option("--save-panels", is_flag=True, help="Keep the query images under objects/<id>/query/.")
@click.option("--prompt-version", default="query_v1", show_default=True, help="Template in prompts/.")
@click.option("--panel-workers", type=click.IntRange(0), default=None, metavar="N",
              help="Processes that read views and build the panels while this one keeps the requests in "
                   "flight; they run at the lowest CPU priority (0: build them here) [default: the CPUs "
                   "available with --backend http and --workers 1, else 0]. docs/scale.md")
@force_option
@workers_option
@executor_options
@quiet_option
def query(ws, min_confidence, panel_size, panel_format, save_panels, prompt_version, panel_workers, force, workers,
          executor, ray_address, cpus_per_worker, gpus_per_worker, quiet, **opts):
    """Ask a vision-language model for each part's material and Shore range.

    Per (view, part): a three-panel image (whole object | part highlighted | close-up)
    and the prompt; answers are validated against the schema and cached in
    WS/cache/vlm-<host>.sqlite, so a rerun never repeats a finished call.
    """
    workspace = Workspace.open(ws)
    vlm = pop_vlm_options(opts)
    backend = vlm["backend"]
    options = backend_options(**vlm, table=workspace.materials)
    if backend == "mock":
        click.echo("query: mock backend - answers come from ground truth (or a colour rule), not a model", err=True)
    one_process = workers == 1 and executor == "local"
    if panel_workers and not one_process:
        raise UserError("--panel-workers applies to one local process (--workers 1, --executor local); "
                        "with several workers each one builds its own panels")
    if panel_workers is None:
        panel_workers = usable_cpus() if backend == "http" and one_process else 0
    stage = QueryStage(backend=backend, backend_options=options, min_confidence=min_confidence,
                       panel_size=panel_size, panel_format=panel_format, save_panels=save_panels,
                       prompt_version=prompt_version, panel_workers=panel_workers)
    report = run_stage(workspace, stage, force=force, workers=workers, progress=not quiet,
                       **executor_kwargs(executor, ray_address, cpus_per_worker, gpus_per_worker))
    summary = workspace.read_report("query") or {}
    unread = summary.get("failed_views", 0)
    click.echo(f"workspace totals (every object's query record, this run's and earlier ones): calls made "
               f"{summary.get('calls_made', 0)}, cached {summary.get('calls_cached', 0)}; answers "
               f"{summary.get('answers', {})}" + (f"; {unread} views could not be read (physlabel status)" if unread else ""))
    finish(report)
