"""The region table: what the model predicted, per region and for the object, in numbers a
vision-language model may quote, and the facts the grounding check compares its text with.

Per region (the segmenter's parts that hold at least predict.MIN_REGION_SHARE of the
object, numbered 1..n by decreasing area as in the picture): the median and spread (10th
and 90th percentile of the region's pixels) of friction, Shore hardness (0-200 axis),
Young's modulus, density and grip force; the nearest material of the material table
(predict.nearest_material on the medians); the area share; and the predictor's
out-of-training-range flags (predict.check_ranges on the region's pixels). The object row
has the mass (clamped to the training range, the raw value and the range when clamped)
and the region needing the lowest grip force.

Numbers are shown rounded (`show`: friction to 0.01, Shore to a whole reading, the others
to three significant figures); each fact keeps that rounding step so the check knows how
exact a quoted number can be.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from physlabel.material_table import MaterialTable
from physlabel.predict import G, MAP_NAMES, Prediction, check_ranges, summarize

PROPERTIES = MAP_NAMES + ("grip_force",)
SPREAD = (10, 90)  # percentiles of a region's pixels given as its spread
LABELS = {"friction": "friction μ", "shore": "Shore", "youngs_modulus": "Young's modulus", "density": "density",
          "grip_force": "grip force", "mass": "mass"}
# display unit per quantity and its factor to SI; Young's modulus picks its unit by size
UNITS = {"friction": ("", 1.0), "density": ("g/cm³", 1000.0), "grip_force": ("N", 1.0), "mass": ("kg", 1.0),
         "acceleration": ("m/s²", 1.0)}
MODULUS_UNITS = (("GPa", 1e9), ("MPa", 1e6), ("kPa", 1e3), ("Pa", 1.0))


@dataclass(frozen=True)
class Fact:
    """One number of the table. value in SI (kg, N, Pa, kg/m³; Shore on the 0-200 axis);
    step: the rounding of its shown form, in the same unit."""

    quantity: str
    value: float
    step: float
    region: int | None  # None: the object row
    label: str
    flag: str | None = None  # the out-of-range flag that goes with it


@dataclass(frozen=True)
class Spread:
    quantity: str
    region: int
    lo: Fact
    hi: Fact


def _sig3(v: float) -> tuple[str, float]:
    """v to three significant figures: (text, rounding step)."""
    if v == 0 or not math.isfinite(v):
        return ("0" if v == 0 else str(v)), 1e-3
    e = math.floor(math.log10(abs(v)))
    decimals = 2 - e
    rounded = round(v, decimals)
    if rounded and math.floor(math.log10(abs(rounded))) > e:  # 9.996 -> 10.0: one digit fewer after the point
        decimals -= 1
        rounded = round(v, decimals)
    return f"{rounded:.{max(decimals, 0)}f}", 10.0 ** -decimals


def modulus_unit(pa: float) -> tuple[str, float]:
    return next(((u, f) for u, f in MODULUS_UNITS if abs(pa) >= f), MODULUS_UNITS[-1])


def shore_reading(axis: float) -> tuple[str, float]:
    """(scale, reading) of a value on the 0-200 axis: A below 100, D from 100."""
    return ("D", axis - 100.0) if axis >= 100 else ("A", axis)


def show(quantity: str, value: float) -> tuple[str, float]:
    """(shown text with its unit, rounding step in SI) of one value."""
    if quantity == "shore":
        scale, reading = shore_reading(value)
        return f"{scale} {round(reading):.0f}", 1.0
    if quantity == "friction":
        return f"{value:.2f}", 0.01
    name, factor = modulus_unit(value) if quantity == "youngs_modulus" else UNITS[quantity]
    text, step = _sig3(value / factor)
    return f"{text} {name}".strip(), step * factor


def show_range(quantity: str, lo: float, hi: float) -> str:
    """"D 90–95", "2.31–2.52 g/cm³", "0.41–0.48"; each end with its own unit or scale where they differ."""
    a, b = show(quantity, lo)[0], show(quantity, hi)[0]
    if a == b:  # a spread within the rounding
        return a
    if quantity == "shore":
        (s1, r1), (s2, r2) = shore_reading(lo), shore_reading(hi)
        return f"{s1} {round(r1):.0f}–{round(r2):.0f}" if s1 == s2 else f"{a}–{b}"
    unit = a.partition(" ")[2]
    return f"{a.partition(' ')[0]}–{b}" if unit and b.partition(" ")[2] == unit else f"{a}–{b}"


def _stats(values: np.ndarray) -> dict[str, float]:
    lo, med, hi = np.nanpercentile(values, [SPREAD[0], 50, SPREAD[1]])
    return {"median": round(float(med), 6), "p10": round(float(lo), 6), "p90": round(float(hi), 6)}


def region_flag(region: int, flags: list[dict[str, Any]]) -> str | None:
    """One sentence for a region's out-of-range properties, or None."""
    if not flags:
        return None
    shares = ", ".join(f"{LABELS[f['property']]} {f['share']:.0%}" for f in flags)
    return f"region {region} outside the training range: {shares} of its pixels"


def mass_flag(pred: Prediction) -> str | None:
    """The predictor's doubt about the mass, in words, or None."""
    report = pred.out_of_range or {}
    if report.get("checked") is False:
        return "mass and maps not checked against the training ranges (the checkpoint stores none)"
    mass = report.get("mass") or {}
    if mass.get("range_kg") is None and "mass" in report:
        return "mass from an untrained mass head (the training split had no masses)"
    if mass.get("clamped"):
        return (f"mass outside the training range {show_range('mass', *mass['range_kg'])}: clamped from "
                f"{show('mass', mass['raw_kg'])[0]}")
    return None


def build_table(pred: Prediction, regions: np.ndarray, materials: MaterialTable, train_ranges: dict | None,
                **about: Any) -> tuple[dict[str, Any], np.ndarray]:
    """(the table as JSON-ready dict, the region map renumbered as the table numbers them:
    1..n by decreasing area, 0 off the object and for regions too small to report)."""
    summary = summarize(pred, regions, materials)
    total = int(pred.mask.sum())
    force = pred.grip_force()
    maps = {**pred.maps, "grip_force": force}
    numbered = np.zeros(regions.shape, np.int32)
    rows = []
    for new, base in enumerate(sorted(summary["regions"], key=lambda r: -r["area_px"]), start=1):
        sel = (regions == base["region"]) & pred.mask
        numbered[sel] = new
        row: dict[str, Any] = {"region": new, "area_share": round(base["area_px"] / total, 4),
                               "area_px": base["area_px"], "bbox": base["bbox"],
                               "nearest_material": base["nearest_material"],
                               "material_distance": base["material_distance"]}
        row.update({name: _stats(maps[name][sel]) for name in PROPERTIES})
        flags = []
        if train_ranges:
            _, report, _ = check_ranges(pred.maps, sel, pred.mass_kg, train_ranges)
            flags = [{"property": name, "share": entry["share"], "range": entry["range"]}
                     for name, entry in report["maps"].items() if entry["share"] > 0]
        row["flags"], row["flag"] = flags, region_flag(new, flags)
        rows.append(row)
    best = min(rows, key=lambda r: r["grip_force"]["median"]) if rows else None
    mass_report = (pred.out_of_range or {}).get("mass") or {}
    table = {
        **about,
        "object": {"mass_kg": round(pred.mass_kg, 6),
                   "mass_raw_kg": None if pred.mass_raw_kg is None else round(pred.mass_raw_kg, 6),
                   "mass_range_kg": mass_report.get("range_kg"), "mass_clamped": bool(mass_report.get("clamped")),
                   "mass_flag": mass_flag(pred), "regions": len(rows),
                   "lowest_force_region": best["region"] if best else None,
                   "min_grip_force_n": best["grip_force"]["median"] if best else None},
        "regions": rows,
        "grasp": {"formula": "F = m g / (2 μ), two-finger pinch", "g": G},
        "spread": f"p{SPREAD[0]}-p{SPREAD[1]} of the region's pixels",
        "units": {"friction": "1", "shore": "0-200 axis (A 0-100, D 100-200)", "youngs_modulus": "Pa",
                  "density": "kg/m^3", "grip_force": "N", "mass": "kg"},
        "warnings": summary["warnings"], "preprocess": summary["preprocess"],
    }
    return table, numbered


def facts(table: dict[str, Any]) -> tuple[list[Fact], list[Spread]]:
    """Every number of the table (as `table_text` shows it) and every region's spreads."""
    out: list[Fact] = []
    spreads: list[Spread] = []

    def fact(quantity, value, region, label, flag=None) -> Fact:
        f = Fact(quantity, float(value), show(quantity, value)[1], region, label, flag)
        out.append(f)
        return f

    obj = table["object"]
    flag = obj.get("mass_flag")
    fact("mass", obj["mass_kg"], None, "object mass", flag)
    if obj.get("mass_clamped"):
        fact("mass", obj["mass_raw_kg"], None, "raw mass before the clamp", flag)
    if flag and obj.get("mass_range_kg"):
        for end in obj["mass_range_kg"]:
            fact("mass", end, None, "mass training range", flag)
    for row in table["regions"]:
        r = row["region"]
        flagged = {f["property"] for f in row.get("flags", [])}
        for name in PROPERTIES:
            stats = row[name]
            flag = row.get("flag") if name in flagged else None
            fact(name, stats["median"], r, f"region {r} {LABELS[name]} median", flag)
            lo = fact(name, stats["p10"], r, f"region {r} {LABELS[name]} p{SPREAD[0]}", flag)
            hi = fact(name, stats["p90"], r, f"region {r} {LABELS[name]} p{SPREAD[1]}", flag)
            spreads.append(Spread(name, r, lo, hi))
    fact("acceleration", table["grasp"]["g"], None, "g in the grip-force formula")
    return out, spreads


def table_text(table: dict[str, Any]) -> str:
    """The table as the prompt gives it: one line for the object, one per region."""
    obj = table["object"]
    lines = [f"object: mass {show('mass', obj['mass_kg'])[0]}"
             + (f" [flag: {obj['mass_flag']}]" if obj.get("mass_flag") else "")]
    if obj.get("lowest_force_region"):
        best = table["regions"][obj["lowest_force_region"] - 1]
        lines.append(f"lowest grip force: region {best['region']} ({best['nearest_material']}), "
                     f"{show('grip_force', obj['min_grip_force_n'])[0]}; grip force F = m g / (2 μ) for a "
                     f"two-finger pinch, g = {table['grasp']['g']} m/s²")
    lines.append(f"regions ({len(table['regions'])}; numbered as in the second image; each value is the median "
                 f"over the region, with its spread p{SPREAD[0]}–p{SPREAD[1]} in brackets):")
    for row in table["regions"]:
        cells = [f"{row['area_share']:.0%} of the object", f"nearest material {row['nearest_material']}"]
        for name in PROPERTIES:
            s = row[name]
            shown = show(name, s["median"])[0]
            cells.append(f"{LABELS[name]} {shown} [{show_range(name, s['p10'], s['p90'])}]")
        lines.append(f"region {row['region']}: " + "; ".join(cells))
        if row.get("flag"):
            lines.append(f"  flag: {row['flag']}")
    return "\n".join(lines)


def region_picture(rgb: np.ndarray, numbered: np.ndarray) -> np.ndarray:
    """The image with the table's regions coloured, outlined and numbered."""
    from physlabel.segment.preview import overlay

    return overlay(rgb, numbered)
