"""What the mock backend says on the ask and describe tasks: answers built from the region
table (hints["table"]), with the table's own rounding, so the whole path (prompt, cache,
grounding, retry, marking) runs without a model. It cannot see: the object is "an
object" and regions are named by number and nearest material.

Follow-up questions use the conversation: a question about "it" or "that region" with no
region number is about the first region the previous answer named. With probability
`invent` an answer also states a mass the table does not have (what the grounding check
must catch).
"""
from __future__ import annotations

import re
from typing import Any

import numpy as np

from physlabel.ask.table import show, show_range
from physlabel.vlm.base import VLMRequest

# "it" is the object; these point at a region the conversation named before
_FOLLOW_UP = re.compile(r"\b(?:that|this|the same)\s+(?:region|part|one)\b|\bthere\b", re.IGNORECASE)
_REGION = re.compile(r"\bregion\s*#?\s*(\d+)", re.IGNORECASE)


def _value(row: dict[str, Any], name: str) -> str:
    return show(name, row[name]["median"])[0]


def _spread(row: dict[str, Any], name: str) -> str:
    return show_range(name, row[name]["p10"], row[name]["p90"])


def _region_line(row: dict[str, Any]) -> str:
    return (f"Region {row['region']} ({row['nearest_material']}, {row['area_share']:.0%} of the object) has friction "
            f"μ {_value(row, 'friction')}, Shore {_value(row, 'shore')} ({_spread(row, 'shore')}), Young's modulus "
            f"{_value(row, 'youngs_modulus')}, density {_value(row, 'density')} and needs a grip force of "
            f"{_value(row, 'grip_force')}.")


def _extreme(rows: list[dict[str, Any]], name: str, words: tuple[str, str]) -> str:
    top = max(rows, key=lambda r: r[name]["median"])
    low = min(rows, key=lambda r: r[name]["median"])
    text = f"The {words[0]} region is region {top['region']} ({top['nearest_material']}, {_value(top, name)})"
    if low is not top:
        text += f"; the {words[1]} is region {low['region']} ({low['nearest_material']}, {_value(low, name)})"
    return text + "."


def _mass(table: dict[str, Any]) -> str:
    obj = table["object"]
    text = f"The object weighs about {show('mass', obj['mass_kg'])[0]}."
    if obj.get("mass_flag"):
        text += f" The model flags this mass: {obj['mass_flag']}."
    return text


def _answer(question: str, table: dict[str, Any], previous: str | None) -> str:
    rows = table["regions"]
    if not rows:
        return _mass(table) + " The table has no regions."
    q = question.lower()
    named = [int(x) for x in _REGION.findall(question) if 1 <= int(x) <= len(rows)]
    if not named and previous and _FOLLOW_UP.search(question):
        named = [int(x) for x in _REGION.findall(previous) if 1 <= int(x) <= len(rows)][:1]
    if named and not re.search(r"heav|mass|weigh", q):
        return " ".join(_region_line(rows[k - 1]) for k in dict.fromkeys(named))
    if re.search(r"heav|mass|weigh", q):
        return _mass(table)
    if re.search(r"grip|grasp|hold|pick|force|squeez", q):
        obj = table["object"]
        best = rows[obj["lowest_force_region"] - 1]
        return (f"Grip it at region {best['region']} ({best['nearest_material']}): it needs the lowest grip force, "
                f"{show('grip_force', obj['min_grip_force_n'])[0]}, with friction μ {_value(best, 'friction')}.")
    if re.search(r"hard|soft|shore", q):
        return _extreme(rows, "shore", ("hardest", "softest"))
    if re.search(r"stiff|modulus|young|rigid|flexib", q):
        return _extreme(rows, "youngs_modulus", ("stiffest", "most flexible"))
    if re.search(r"dens", q):
        return _extreme(rows, "density", ("densest", "least dense"))
    if re.search(r"slip|friction|grippy", q):
        return _extreme(rows, "friction", ("grippiest", "most slippery"))
    parts = ", ".join(f"region {r['region']} {r['nearest_material']} ({r['area_share']:.0%})" for r in rows)
    return f"It has {len(rows)} regions: {parts}. " + _mass(table)


def _caption(table: dict[str, Any]) -> str:
    rows = table["regions"]
    obj = table["object"]
    parts = [f"a {r['nearest_material']} region {r['region']} (Shore {_spread(r, 'shore')}, {_value(r, 'density')})"
             for r in rows]
    text = "an object: " + (" with ".join([parts[0], ", ".join(parts[1:])]) if len(parts) > 1 else
                            parts[0] if parts else "no regions")
    text += f"; about {show('mass', obj['mass_kg'])[0]}"
    if obj.get("lowest_force_region"):
        best = rows[obj["lowest_force_region"] - 1]
        text += (f"; grip lowest-force region: region {best['region']} ({best['nearest_material']}), "
                 f"{show('grip_force', obj['min_grip_force_n'])[0]}")
    return text


def mock_answer(request: VLMRequest, rng: np.random.Generator, invent: float) -> str:
    table = request.hints.get("table") or {"regions": [], "object": {"mass_kg": 0.0}}
    history = [m for m in request.messages if m["role"] != "system"]
    if request.hints.get("retry"):  # asked again after ungrounded numbers: answer the question anew
        question = next((m["content"] for m in reversed(history) if m["role"] == "user"), request.prompt)
        history = history[:-2]
    else:
        question = request.prompt
    previous = next((m["content"] for m in reversed(history) if m["role"] == "assistant"), None)
    text = _caption(table) if request.task == "describe" else _answer(question, table, previous)
    if invent and rng.random() < invent:
        made_up = table["object"]["mass_kg"] * float(rng.uniform(2.5, 4.0)) + 0.1
        text += f" It weighs about {made_up:.2f} kg." if request.task == "ask" else f"; roughly {made_up:.2f} kg in all"
    return text
