"""`physlabel run WS`: segment, query, refine and rasterize in order, with every stage's
options, from flags or from one pipeline configuration file (physlabel/pipeline_config.py).

The options of `run` are made from the stage commands themselves, so they never drift:
- the shared ones (--workers, --executor, --force, -q, ...) go to every stage that has them;
- the model options (--backend, --url, --model, ...) go to query and refine, as the stage
  commands name them;
- every other option of a stage is --<stage>-<option> (--segment-backend, --query-min-confidence,
  --rasterize-labels, ...).
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import click
from click.core import ParameterSource

from physlabel.errors import UserError
from physlabel.pipeline_config import PIPELINE, SHARED, load_pipeline_config
from physlabel.workspace import Workspace

from physlabel.cli.query_cmd import query
from physlabel.cli.refine_cmd import refine
from physlabel.cli.segment_cmd import segment
from physlabel.cli.stage_cmds import rasterize
from physlabel.cli.vlm_options import VLM_OPTION_NAMES

STAGE_COMMANDS: dict[str, click.Command] = {"segment": segment, "query": query, "refine": refine,
                                            "rasterize": rasterize}
VLM_STAGES = ("query", "refine")


def _stage_options(command: click.Command) -> list[click.Option]:
    return [p for p in command.params if isinstance(p, click.Option)]


def _run_options() -> tuple[list[click.Option], dict[str, tuple[tuple[str, ...], str]]]:
    """run's options, and per option name the stages it goes to and the name it has there."""
    options: list[click.Option] = []
    routes: dict[str, tuple[tuple[str, ...], str]] = {}
    for stage, command in STAGE_COMMANDS.items():
        for opt in _stage_options(command):
            if opt.name in SHARED or (opt.name in VLM_OPTION_NAMES and stage in VLM_STAGES):
                if opt.name in routes:
                    continue
                targets = tuple(s for s, c in STAGE_COMMANDS.items() if opt.name in {o.name for o in _stage_options(c)})
                if opt.name in VLM_OPTION_NAMES:
                    targets = tuple(s for s in targets if s in VLM_STAGES)
                name, flags = opt.name, list(opt.opts)
                where = "" if opt.name in SHARED else " [query, refine]"
            else:
                name = opt.name if opt.name.startswith(f"{stage}_") else f"{stage}_{opt.name}"
                flags, targets, where = [f"--{name.replace('_', '-')}"], (stage,), ""
            default = f" [{stage if len(targets) == 1 else 'stage'} default: {opt.default}]" \
                if opt.default not in (None, False) and not opt.is_flag else ""
            options.append(click.Option([name, *flags], type=None if opt.is_flag else opt.type, is_flag=opt.is_flag,
                                        default=None, show_default=False, metavar=opt.metavar,
                                        help=f"{opt.help or ''}{where}{default}".strip()))
            routes[name] = (targets, opt.name)
    return options, routes


RUN_OPTIONS, ROUTES = _run_options()


def _explicit(ctx: click.Context, name: str) -> bool:
    return ctx.get_parameter_source(name) in (ParameterSource.COMMANDLINE, ParameterSource.ENVIRONMENT)


def _run(ctx: click.Context, ws: str, config: str | None, **values: Any) -> None:
    """Run segment, query, refine and rasterize in order.

    Each stage takes its options from --config FILE (a table per stage, [run] for the
    shared ones; example: docs/pipeline.example.toml), then from the flags below, which
    win. Every value is checked before any stage starts; the effective configuration is
    stored in WS/pipeline.json and shown by `physlabel status`. Each stage skips what is
    finished with the same settings, so `run` also resumes an interrupted pipeline. Exit
    status: 0, or 1 when objects failed on the model server or on a bug (rerun to retry),
    or 2 on a usage error.
    """
    workspace = Workspace.open(ws)
    options_of = {s: {o.name for o in _stage_options(c)} for s, c in STAGE_COMMANDS.items()}
    file_values = load_pipeline_config(config, options_of) if config else {}
    contexts: dict[str, click.Context] = {}
    for stage, command in STAGE_COMMANDS.items():
        defaults = {k: v for k, v in file_values.get("run", {}).items() if k in options_of[stage]}
        defaults.update(file_values.get(stage, {}))
        for name, (targets, stage_name) in ROUTES.items():
            if stage in targets and _explicit(ctx, name):
                defaults[stage_name] = values[name]
        try:
            contexts[stage] = command.make_context(f"physlabel {stage}", [ws], default_map=defaults, parent=ctx)
        except click.UsageError as exc:
            where = f"{config} [{stage}]" if config else f"physlabel run ({stage})"
            raise UserError(f"{where}: {exc.format_message()}") from None
    workspace.write_pipeline({"written": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                              "config_file": str(Path(config).resolve()) if config else None,
                              "stages": {s: {k: v for k, v in c.params.items() if k != "ws"}
                                         for s, c in contexts.items()}})
    exit_code = 0
    with workspace.lock():  # one holder for the whole pipeline, not one per stage
        for stage in PIPELINE:
            try:
                with contexts[stage] as sub:
                    STAGE_COMMANDS[stage].invoke(sub)
            except click.exceptions.Exit as exc:  # objects failed; the later stages go on with the others
                exit_code = max(exit_code, exc.exit_code)
    if exit_code:
        ctx.exit(exit_code)


run = click.Command(
    "run", callback=click.pass_context(_run), help=_run.__doc__,
    params=[click.Argument(["ws"], type=click.Path(file_okay=False)),
            click.Option(["--config"], type=click.Path(exists=True, dir_okay=False), default=None,
                         help="Pipeline configuration (TOML): a table per stage with its options; flags win."),
            *RUN_OPTIONS])
