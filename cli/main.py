"""The `physlabel` command: parses options and calls library functions of the same names.

Each command lives in its own module under cli/; this file only assembles them and turns
UserError into one line on stderr with exit status 2 (never a traceback).
"""
from __future__ import annotations

import importlib
import logging
import sys

import click

from physlabel import __version__
from physlabel.errors import UserError

# (module under physlabel.cli, attribute): one click command each, in --help order.
COMMANDS = [
    ("synth_cmd", "synth"),
    ("ingest_cmd", "ingest"),
    ("stage_cmds", "segment"),
    ("stage_cmds", "query"),
    ("stage_cmds", "refine"),
    ("stage_cmds", "rasterize"),
    ("stage_cmds", "run"),
    ("status_cmd", "status"),
    ("score_cmd", "score"),
    ("materials_cmd", "materials"),
    ("train_cmd", "train"),
    ("predict_cmd", "predict"),
    ("predict_cmd", "evaluate"),
    ("demo_cmd", "demo"),
]


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="physlabel")
@click.option("-v", "--verbose", count=True, help="More log output (-v info, -vv debug).")
def cli(verbose: int) -> None:
    """Dense physical-property pseudo-labels for object images.

    Pipeline: ingest -> segment -> query -> refine -> rasterize -> train -> predict.
    Every stage reads and writes one workspace folder, skips finished objects and resumes
    after a crash.
    """
    level = logging.WARNING - 10 * min(verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")


def _register() -> None:
    for module_name, attr in COMMANDS:
        try:
            module = importlib.import_module(f"physlabel.cli.{module_name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"physlabel.cli.{module_name}":
                continue  # command not built in this checkout
            raise
        command = getattr(module, attr, None)
        if command is not None:
            cli.add_command(command)


_register()


def main(argv: list[str] | None = None) -> None:
    try:
        cli.main(args=argv, prog_name="physlabel", standalone_mode=False)
    except UserError as exc:
        click.echo(f"physlabel: error: {exc}", err=True)
        sys.exit(2)
    except click.exceptions.Abort:
        click.echo("physlabel: aborted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        click.echo("physlabel: interrupted; finished objects are kept, rerun to resume", err=True)
        sys.exit(130)
    except OSError as exc:
        # Disk full, read-only workspace, permission denied: one line, finished work stays.
        click.echo(f"physlabel: error: {exc.strerror or exc} ({exc.filename or ''})".rstrip(" ()"), err=True)
        sys.exit(1)


if __name__ == "__main__":
    main()
