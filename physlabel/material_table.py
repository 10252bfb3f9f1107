"""The material table: the closed vocabulary and its physical values, loaded from TOML.

The bundled table is `materials/materials.toml` (installed as `physlabel.materials`). A user
table either replaces it (`mode = "replace"`, the default) or extends it
(`mode = "extend"`: entries add new materials or override bundled ones by name).
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Iterator

from physlabel.errors import UserError

SHORE_SCALES = ("A", "D")
E_SOURCES = ("shore", "table")
_PROPERTY_FIELDS = ("density", "youngs_modulus", "poisson", "friction")


@dataclass(frozen=True)
class ValueRange:
    """A typical value with its plausible range and where the numbers come from."""

    typ: float
    min: float
    max: float
    source: str
    estimate: bool = False

    def clip(self, value: float) -> float:
        return min(max(value, self.min), self.max)


@dataclass(frozen=True)
class ShoreRange:
    """Typical durometer reading (0-100) on one scale."""

    scale: str
    typ: float
    min: float
    max: float
    source: str
    estimate: bool = False


@dataclass(frozen=True)
class Material:
    name: str
    id: int
    e_from: str  # with `rasterize --youngs table` only: "shore" E from the reading; "table" E is youngs_modulus.typ
    density: ValueRange  # kg/m^3
    youngs_modulus: ValueRange  # Pa
    poisson: ValueRange
    friction: ValueRange  # dry kinetic coefficient
    shore: ShoreRange


class MaterialTable:
    """An ordered, validated vocabulary; ids are stable integers used in the shards."""

    def __init__(self, materials: list[Material], sources: dict[str, str]):
        self._materials = sorted(materials, key=lambda m: m.id)
        self.sources = dict(sources)
        self.by_name = {m.name: m for m in self._materials}
        self.by_id = {m.id: m for m in self._materials}

    @property
    def names(self) -> list[str]:
        return [m.name for m in self._materials]

    def __iter__(self) -> Iterator[Material]:
        return iter(self._materials)

    def __len__(self) -> int:
        return len(self._materials)

    def __getitem__(self, name: str) -> Material:
        try:
            return self.by_name[name]
        except KeyError:
            raise KeyError(f"unknown material {name!r} (vocabulary: {', '.join(self.names)})") from None


def bundled_table_text() -> str:
    return resources.files("physlabel.materials").joinpath("materials.toml").read_text()


def load_table(path: str | Path | None = None) -> MaterialTable:
    """The bundled table, or a user table that replaces or extends it."""
    bundled = _parse(tomllib.loads(bundled_table_text()), "bundled materials.toml")
    if path is None:
        return bundled
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"material table {path}: file not found") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"material table {path}: not valid TOML ({exc})") from None
    except OSError as exc:  # a directory, no permission
        raise UserError(f"material table {path}: cannot read it ({exc.strerror or exc})") from None
    mode = doc.get("mode", "replace")
    if mode not in ("replace", "extend"):
        raise UserError(f"material table {path}: mode must be 'replace' or 'extend', not {mode!r}")
    if mode == "replace":
        return _parse(doc, str(path))
    where = str(path)
    entries = doc.get("materials") or {}
    if not isinstance(entries, dict):
        raise UserError(f"material table {where}: materials must be [materials.<name>] tables")
    merged = {name: _raw_entry(m) for name, m in bundled.by_name.items()}
    next_id = max(m.id for m in bundled) + 1
    for name, entry in entries.items():
        if not isinstance(entry, dict):  # checked here, before it is merged, as _parse_material says it
            raise UserError(f"material table {where}: material {name!r}: must be a table")
        entry = dict(entry)
        if "id" not in entry:
            entry["id"] = merged[name]["id"] if name in merged else next_id
        if _is_int(entry["id"]):  # a bad id is _parse_material's to report
            next_id = max(next_id, entry["id"] + 1)
        merged[name] = entry
    sources = {**bundled.sources, **_check_sources(doc.get("sources"), where)}
    return _parse({"materials": merged, "sources": sources}, where)


def table_to_toml(table: MaterialTable) -> str:
    """Serialise a table (the workspace keeps the one it was built with)."""
    lines = ["schema_version = 1", ""]
    for m in table:
        lines.append(f"[materials.{m.name}]")
        lines.append(f"id = {m.id}")
        lines.append(f'e_from = "{m.e_from}"')
        for field in _PROPERTY_FIELDS:
            r: ValueRange = getattr(m, field)
            est = ", estimate = true" if r.estimate else ""
            lines.append(f'{field} = {{ typ = {r.typ!r}, min = {r.min!r}, max = {r.max!r}, '
                         f'source = {_q(r.source)}{est} }}')
        s = m.shore
        est = ", estimate = true" if s.estimate else ""
        lines.append(f'shore = {{ scale = "{s.scale}", typ = {s.typ!r}, min = {s.min!r}, '
                     f'max = {s.max!r}, source = {_q(s.source)}{est} }}')
        lines.append("")
    lines.append("[sources]")
    lines += [f"{k} = {_q(v)}" for k, v in table.sources.items()]
    return "\n".join(lines) + "\n"


def _q(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _raw_entry(m: Material) -> dict[str, Any]:
    entry: dict[str, Any] = {"id": m.id, "e_from": m.e_from}
    for field in _PROPERTY_FIELDS + ("shore",):
        entry[field] = dict(vars(getattr(m, field)))
    return entry


def _parse(doc: dict[str, Any], where: str) -> MaterialTable:
    entries = doc.get("materials")
    if entries is not None and not isinstance(entries, dict):
        raise UserError(f"material table {where}: materials must be [materials.<name>] tables")
    if not entries:
        raise UserError(f"material table {where}: no [materials.<name>] entries")
    sources = _check_sources(doc.get("sources"), where)
    materials = [_parse_material(name, entry, where, sources) for name, entry in entries.items()]
    ids = [m.id for m in materials]
    if len(set(ids)) != len(ids):
        raise UserError(f"material table {where}: material ids are not unique ({sorted(ids)})")
    return MaterialTable(materials, sources)


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)  # TOML true is not the id 1


def _check_sources(raw: Any, where: str) -> dict[str, str]:
    """[sources]: key = "citation" lines (absent = none)."""
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise UserError(f"material table {where}: sources must be a [sources] table of key = \"text\" lines")
    for key, text in raw.items():
        if not isinstance(text, str):
            raise UserError(f"material table {where}: sources, {key!r}: must be text, not {type(text).__name__}")
    return raw


def _parse_material(name: str, entry: Any, where: str, sources: dict) -> Material:
    here = f"material table {where}: material {name!r}"
    if not name.replace("_", "").isalnum() or name != name.lower():
        raise UserError(f"{here}: names are lower-case letters, digits and '_'")
    if not isinstance(entry, dict):
        raise UserError(f"{here}: must be a table")
    missing = [f for f in ("id", "e_from", *_PROPERTY_FIELDS, "shore") if f not in entry]
    if missing:
        raise UserError(f"{here}: missing field(s) {', '.join(missing)}")
    if not _is_int(entry["id"]) or entry["id"] < 0:
        raise UserError(f"{here}: id must be a non-negative integer")
    if entry["e_from"] not in E_SOURCES:
        raise UserError(f"{here}: e_from must be one of {E_SOURCES}")
    ranges = {f: _parse_range(entry[f], f"{here}, {f}", sources) for f in _PROPERTY_FIELDS}
    _check_physical(ranges, here)
    shore = entry["shore"]
    if not isinstance(shore, dict) or shore.get("scale") not in SHORE_SCALES:
        raise UserError(f"{here}, shore: needs scale = \"A\" or \"D\"")
    srange = _parse_range({k: v for k, v in shore.items() if k != "scale"}, f"{here}, shore", sources)
    if not 0 <= srange.min <= srange.max <= 100:
        raise UserError(f"{here}, shore: readings must satisfy 0 <= min <= max <= 100")
    return Material(
        name=name, id=entry["id"], e_from=entry["e_from"], **ranges,
        shore=ShoreRange(scale=shore["scale"], typ=srange.typ, min=srange.min, max=srange.max,
                         source=srange.source, estimate=srange.estimate),
    )


def _parse_range(raw: Any, here: str, sources: dict) -> ValueRange:
    if not isinstance(raw, dict):
        raise UserError(f"{here}: must be {{typ, min, max, source}}")
    missing = [k for k in ("typ", "min", "max", "source") if k not in raw]
    if missing:
        raise UserError(f"{here}: missing {', '.join(missing)}")
    try:
        if any(isinstance(raw[k], bool) for k in ("typ", "min", "max")):
            raise TypeError("a bool is not a number")
        typ, lo, hi = (float(raw[k]) for k in ("typ", "min", "max"))
    except (TypeError, ValueError):
        raise UserError(f"{here}: typ, min and max must be numbers") from None
    if not all(math.isfinite(v) for v in (typ, lo, hi)) or not lo <= typ <= hi:
        raise UserError(f"{here}: needs finite min <= typ <= max (got {lo}, {typ}, {hi})")
    source = raw["source"]
    if not isinstance(source, str):
        raise UserError(f"{here}: source must be text (a [sources] key or a citation)")
    if not source.strip():
        raise UserError(f"{here}: source is empty")
    if sources and source not in sources and " " not in source:
        raise UserError(f"{here}: source key {source!r} is not listed in [sources]")
    estimate = raw.get("estimate", False)
    if not isinstance(estimate, bool):  # bool("no") is True
        raise UserError(f"{here}: estimate must be true or false, not {estimate!r}")
    return ValueRange(typ=typ, min=lo, max=hi, source=source, estimate=estimate)


def _check_physical(r: dict[str, ValueRange], here: str) -> None:
    if r["density"].min <= 0:
        raise UserError(f"{here}, density: must be > 0 kg/m^3")
    if r["youngs_modulus"].min <= 0:
        raise UserError(f"{here}, youngs_modulus: must be > 0 Pa")
    if not (-1 < r["poisson"].min and r["poisson"].max < 0.5):
        raise UserError(f"{here}, poisson: must lie in (-1, 0.5)")
    if r["friction"].min < 0 or r["friction"].max > 5:
        raise UserError(f"{here}, friction: must lie in [0, 5]")
