"""The `physlabel` command: parses options and calls library functions of the same names.

Each command lives in its own module under cli/; this file only assembles them and turns
UserError into one line on stderr with exit status 2 (never a traceback).
"""
from __future__ import annotations

import importlib
import logging

import click

from physlabel import __version__
from physlabel.errors import ItemError, UserError

# (module under physlabel.cli, attribute): one click command each, in --help order.
COMMANDS = [
    ("synth_cmd", "synth"),
    ("ingest_cmd", "ingest"),
    ("segment_cmd", "segment"),
    ("query_cmd", "query"),
    ("refine_cmd", "refine"),
    ("stage_cmds", "rasterize"),
    ("run_cmd", "run"),
    ("status_cmd", "status"),
    ("score_cmd", "score"),
    ("review_cmd", "review"),
    ("materials_cmd", "materials"),
    ("train_cmd", "train"),
    ("predict_cmd", "predict"),
    ("predict_cmd", "evaluate"),  # the `eval` command
    ("ask_cmd", "describe"),
    ("ask_cmd", "ask"),
    ("demo_cmd", "demo"),
]


class _OneLineError(click.ClickException):
    """A user error or an environment failure: one line on stderr, no traceback."""

    def __init__(self, message: str, exit_code: int):
        super().__init__(message)
        self.exit_code = exit_code

    def show(self, file=None) -> None:
        click.echo(f"physlabel: error: {self.format_message()}", err=True)


class _Group(click.Group):
    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except UserError as exc:
            raise _OneLineError(str(exc), 2) from None
        except ItemError as exc:
            # a whole-workspace command (score, review --export) met a record it cannot read;
            # the stages record such an item and go on, these name it and stop
            raise _OneLineError(str(exc), 1) from None
        except OSError as exc:
            # Disk full, read-only workspace, permission denied: finished work stays intact.
            where = f" ({exc.filename})" if exc.filename else ""
            raise _OneLineError(f"{exc.strerror or exc}{where}", 1) from None
        except KeyboardInterrupt:
            raise _OneLineError("interrupted; finished objects are kept, rerun to resume", 130) from None


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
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
    cli.main(args=argv, prog_name="physlabel")


if __name__ == "__main__":
    main()
