"""Prompt templates from prompts/ (installed as physlabel.prompts): `<task>_v<N>.txt`."""
from __future__ import annotations

import re
from importlib import resources

from physlabel.errors import UserError


_VERSION = re.compile(r"[a-z][a-z0-9_]*_v\d+")  # a name inside prompts/, never a path


def load_template(version: str) -> str:
    """The template text of e.g. "query_v1"; the version string goes into every cache key."""
    if not isinstance(version, str) or not _VERSION.fullmatch(version):
        raise UserError(f"prompt version {version!r} is not a template name like query_v1 (the files of prompts/)")
    path = resources.files("physlabel.prompts").joinpath(f"{version}.txt")
    if not path.is_file():
        available = sorted(p.name[:-4] for p in resources.files("physlabel.prompts").iterdir() if p.name.endswith(".txt"))
        raise UserError(f"no prompt template {version!r} (available: {', '.join(available)})")
    return path.read_text(encoding="utf-8")


def render(version: str, **fields: str) -> str:
    try:
        return load_template(version).format(**fields)
    except KeyError as exc:
        raise UserError(f"prompt template {version} needs a value for {exc}") from None
    except (IndexError, ValueError) as exc:  # "{0}", a stray brace
        raise UserError(f"prompt template {version} is not a valid template ({exc}); literal braces are written {{{{ }}}}") from None
