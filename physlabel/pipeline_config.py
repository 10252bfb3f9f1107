"""The pipeline configuration file of `physlabel run --config pipeline.toml`.

One TOML table per stage ([segment], [query], [refine], [rasterize]) whose keys are that
stage command's own options (the names of `physlabel <stage> --help`, with '_' for '-'),
and [run] for the options every stage shares (workers, executor, ...). The values become
the commands' defaults (click's default_map), so they are checked exactly as flags are,
and flags on the command line win. Example: docs/pipeline.example.toml.
"""
from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from physlabel.errors import UserError

PIPELINE = ("segment", "query", "refine", "rasterize")
# Options of several stages that `run` takes once and gives to every stage that has them.
SHARED = ("force", "quiet", "workers", "executor", "ray_address", "cpus_per_worker", "gpus_per_worker")


def load_pipeline_config(path: str | Path, options_of: dict[str, set[str]]) -> dict[str, dict[str, Any]]:
    """{section: {option: value}} from the file, every key checked against `options_of`
    (stage -> its option names); one line naming the file, section and key when wrong."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"cannot read the pipeline configuration {path}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{path} is not valid TOML ({exc}); fix it (example: docs/pipeline.example.toml)") from None
    known = {"run": set(SHARED), **options_of}
    for section, table in doc.items():
        if section not in known:
            raise UserError(f"{path}: unknown section [{section}] (sections: {', '.join(known)})")
        if not isinstance(table, dict):
            raise UserError(f"{path}: {section} must be a table ([{section}] with option = value lines)")
        for key, value in table.items():
            if key not in known[section]:
                raise UserError(f"{path}: [{section}] has no option {key!r} "
                                f"(options: {', '.join(sorted(known[section]))})")
            if isinstance(value, (dict, list)):
                raise UserError(f"{path}: [{section}] {key} must be a single value")
    # as the text a flag would carry, so each value is parsed exactly as that flag's is: click
    # casts a TOML float to an int option by truncating it (2.9 -> 2) and true to 1
    return {section: {key: _as_flag_text(value) for key, value in table.items()} for section, table in doc.items()}


def _as_flag_text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)
