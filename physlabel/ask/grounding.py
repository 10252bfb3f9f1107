"""Is every physical number of a model's answer in the region table?

Each number of the text is read with what follows and precedes it:
- a unit says the quantity, converted to SI: g, kg, mg, lb, oz -> kg; g/cm³, g/cc, g/mL,
  kg/m³ -> kg/m³; Pa, kPa, MPa, GPa -> Pa; N, mN, kN -> N; m/s² (the g of the grip
  formula); lengths, volumes and temperatures are physical but never in the table;
- a Shore reading: "Shore D 92", "D 90–95", "92 Shore A", "hardness 92" (no scale: A or D);
- no unit: the nearest property word of its clause (friction/μ/coefficient, Shore/hardness,
  mass/weighs, density, modulus/stiffness, force) says the quantity, and the number is
  tried in every unit that quantity is quoted in (a density of "2.4" as g/cm³ or kg/m³);
- not physical, not checked: percentages, region numbers ("region 2", "regions 1 and 3",
  "(2)"), counts ("3 regions", "two-finger"), ordinals, the 2 of "2 μ"; a decimal number
  with no unit and no property word is still checked, against every number of the table.
A number matches a fact of its quantity within 5 % or the table's rounding of it, whichever
is wider (Shore: 5 % of the reading). A range ("0.41–0.48", "D 90–95") matches when both
ends lie within one region's spread (p10-p90, with the same tolerance at each end), or
when each end matches a number of the table. A number in a clause that names a region
("region 2 ... 1.1 g/cm³") must be that region's (or the object's); one that matches only
another region's value is ungrounded as misattributed.
"""
from __future__ import annotations

import re
from dataclasses import asdict, dataclass, field
from typing import Any

from physlabel.ask.table import Fact, Spread, facts

REL = 0.05  # relative tolerance of a quoted number
NOT_IN_TABLE = "ungrounded"  # the mark: "[ungrounded: 1.2 kg]"

_NUM = r"(?:\d{1,3}(?:,\d{3})+(?![\d,])|\d+)(?:\.\d+)?|\.\d+"
_SUP = str.maketrans("⁰¹²³⁴⁵⁶⁷⁸⁹⁻⁺−", "0123456789-+-")  # superscript exponents, the minus sign
_EXP = (r"(?:[eE][+\-]?\d+(?![\w])|\s*(?:×|x|\*|·)\s*10\s*(?:\^|\*\*)\s*\(?[+\-−]?\d+\)?"
        r"|\s*(?:×|x|\*|·)\s*10[⁻⁺−]?[⁰¹²³⁴⁵⁶⁷⁸⁹]+)")
NUMBER = re.compile(rf"(?:(?<![\w.,])|(?<=\b[AD]))({_NUM})({_EXP})?(?![\w.]*\d)")
RANGE_GAP = re.compile(r"\s*(?P<word>–|—|‑|-|to|and)\s*(?:(?P<scale>[AD])\s?)?")

_CUBE = r"(?:\s*\^\s*3|³|3(?![\d.]))"  # "cm³", "cm^3", "cm3"; not "cm 3"
_INV_CUBE = r"(?:\s*\^\s*-\s*3|⁻³|-3(?![\d.]))"
# (pattern, quantity, factor to SI); order matters: g/cm³ before g, cm³ before cm
UNITS: list[tuple[re.Pattern, str, float]] = [(re.compile(p), q, f) for p, q, f in [
    (rf"g\s*/\s*(?:cm{_CUBE}|cc\b|m[lL]\b)", "density", 1000.0),
    (rf"g\s*(?:·|\s)\s*cm{_INV_CUBE}", "density", 1000.0),
    (r"(?:g|(?i:grams?))\s+(?i:per)\s+(?i:cubic\s+centimet(?:er|re)|millilit(?:er|re)|cm³|cm3|cc\b)", "density", 1000.0),
    (rf"kg\s*/\s*m{_CUBE}", "density", 1.0),
    (rf"kg\s*(?:·|\s)\s*m{_INV_CUBE}", "density", 1.0),
    (r"(?:kg|(?i:kilograms?))\s+(?i:per)\s+(?i:cubic\s+met(?:er|re)|m³|m3)", "density", 1.0),
    (r"(?i:GPa|gigapascals?)(?![A-Za-z])", "youngs_modulus", 1e9),
    (r"(?i:MPa|megapascals?)(?![A-Za-z])", "youngs_modulus", 1e6),
    (r"(?i:kPa|kilopascals?)(?![A-Za-z])", "youngs_modulus", 1e3),
    (r"(?:Pa|(?i:pascals?))(?![A-Za-z])", "youngs_modulus", 1.0),
    (r"m\s*/\s*s(?:\s*\^\s*2|²|2(?![\d.]))", "acceleration", 1.0),
    (r"(?:kN|(?i:kilonewtons?))(?![A-Za-z])", "grip_force", 1e3),
    (r"(?:mN|(?i:millinewtons?))(?![A-Za-z])", "grip_force", 1e-3),
    (r"(?:N|(?i:newtons?))(?![A-Za-z·/])", "grip_force", 1.0),
    (r"(?:kg|(?i:kilograms?|kilos?))(?![A-Za-z/])", "mass", 1.0),
    (r"(?:mg|(?i:milligrams?))(?![A-Za-z/])", "mass", 1e-6),
    (r"(?:g|(?i:grams?))(?![A-Za-z/])", "mass", 1e-3),
    (r"(?i:lbs?|pounds?)(?![A-Za-z])", "mass", 0.45359237),
    (r"(?i:oz|ounces?)(?![A-Za-z])", "mass", 0.028349523125),
    (rf"(?:(?:c|m)?m{_CUBE}|m[lL]|(?i:lit(?:er|re)s?|millilit(?:er|re)s?))(?![A-Za-z])", "volume", 1.0),
    (r"(?:mm|cm|km|m|(?i:millimet(?:er|re)s?|centimet(?:er|re)s?|met(?:er|re)s?|inch(?:es)?|feet|foot|ft))"
     r"(?![A-Za-z])", "length", 1.0),
    (r"°\s*[CF]|(?i:degrees?\s+(?:celsius|fahrenheit|c\b|f\b))", "temperature", 1.0),
    (r"%|(?i:per\s*cent)", "percent", 1.0),
]]
NOT_PREDICTED = ("volume", "length", "temperature")  # physical, but the table never has them
# unitless numbers of a quantity: the units they may be meant in
UNITLESS = {"mass": (1.0, 1e-3), "density": (1.0, 1000.0), "youngs_modulus": (1.0, 1e3, 1e6, 1e9),
            "grip_force": (1.0,), "friction": (1.0,), "acceleration": (1.0,)}
KEYWORDS = re.compile(r"(?P<shore>shore|hardness|durometer)|(?P<friction>friction|μ|\bmu\b|coefficient|slipper\w*)"
                      r"|(?P<mass>\bmass\w*|weigh\w*|heav\w*)|(?P<density>densit\w*|\bdense\b|ρ|\brho\b)"
                      r"|(?P<youngs_modulus>modul\w*|young\W?s?\b|stiff\w*)|(?P<grip_force>force\w*|newton\w*|squeez\w*)"
                      r"|(?P<acceleration>\bg\s*=\s*$)", re.IGNORECASE)
REGION_REF = re.compile(r"(?i:\b(?:regions?|parts?|segments?|zones?)\s*[,:]?\s*#?\s*|#\s*)"
                        r"(\d+(?:\s*(?:,|and|&|or|to|–|-)\s*\d+)*)(?![\d.])")
PAREN_REF = re.compile(r"\((\d{1,2})\)")
COUNT_AFTER = re.compile(r"\s*-?\s*(?:st|nd|rd|th|regions?|parts?|pieces?|legs?|fingers?|times|x\b|×|areas?|zones?|"
                         r"segments?|sides?|views?|images?|objects?|items?|materials?|colou?rs?|of\s+(?:them|the)|μ|mu\b)",
                         re.IGNORECASE)
CLAUSE_END = re.compile(r"[.;!?](?=\s|$)|\n")  # not ":" ("Shore hardness: 92")
SCALE_BEFORE = re.compile(r"(?:^|[\s(\[,;:/])(?:(?i:shore)[\s\-]*)?([AD])[\s\-]?$")
SCALE_AFTER = re.compile(r"[ \t]*\(?(?:(?i:on\s+the\s+)?(?i:shore)[\s\-]*([AD])\b|([AD])\s*(?i:scale)\b|\(([AD])\))")


@dataclass
class Mention:
    start: int
    end: int
    text: str
    quantity: str
    values: list[float]  # SI (Shore: the 0-200 axis); two for a range
    grounded: bool = False
    matched: list[str] = field(default_factory=list)  # what of the table it matched
    reason: str | None = None
    flags: list[str] = field(default_factory=list)
    regions: list[int] | None = None  # the regions its clause names
    scales: list[str | None] = field(default_factory=list)  # Shore scale of each value, when stated
    unitless: bool = False


@dataclass
class Grounding:
    mentions: list[Mention]

    @property
    def ok(self) -> bool:
        return all(m.grounded for m in self.mentions)

    @property
    def ungrounded(self) -> list[Mention]:
        return [m for m in self.mentions if not m.grounded]

    @property
    def flags(self) -> list[str]:
        return list(dict.fromkeys(f for m in self.mentions if m.grounded for f in m.flags))

    def to_json(self) -> dict[str, Any]:
        return {"ok": self.ok, "checked": len(self.mentions), "ungrounded": [m.text for m in self.ungrounded],
                "numbers": [asdict(m) for m in self.mentions]}


def _number(match: re.Match) -> float:
    value = float(match.group(1).replace(",", ""))
    exp = match.group(2)
    if exp:
        power = re.search(r"[eE]([+\-]?\d+)", exp) or re.search(r"10\s*(?:\^|\*\*)?\s*\(?([+\-]?\d+)",
                                                                  exp.translate(_SUP))
        value *= 10.0 ** max(-300, min(300, int(power.group(1))))  # "2.4e910" is no number of ours either
    return value


_UNIT_GAP = re.compile(r"[ \t\u00a0\u202f]*-?(?!\d)")  # "0.35 kg", "0.35kg", "a 0.35-kg mug"


def _unit_at(text: str, pos: int) -> tuple[str, float, int] | None:
    """(quantity, factor, end) of a unit starting at `pos` (after optional spaces)."""
    m = _UNIT_GAP.match(text, pos)
    at = m.end() if m else pos
    for pattern, quantity, factor in UNITS:
        u = pattern.match(text, at)
        if u:
            return quantity, factor, u.end()
    return None


def _clauses(text: str) -> list[tuple[int, int]]:
    bounds, start = [], 0
    for m in CLAUSE_END.finditer(text):  # a decimal point is never followed by a space: not an end
        bounds.append((start, m.end()))
        start = m.end()
    bounds.append((start, len(text)))
    return bounds


def _region_refs(text: str, n_regions: int) -> list[tuple[int, int, list[int]]]:
    refs = [(m.start(), m.end(), [int(x) for x in re.findall(r"\d+", m.group(1))]) for m in REGION_REF.finditer(text)]
    for m in PAREN_REF.finditer(text):
        if 1 <= int(m.group(1)) <= n_regions and not any(s <= m.start() < e for s, e, _ in refs):
            refs.append((m.start(), m.end(), [int(m.group(1))]))
    for s, e, ids in list(refs):  # "regions 1-3": every region of the run
        if re.search(r"\d\s*(?:to|–|-)\s*\d", text[s:e]) and len(ids) == 2 and ids[0] < ids[1]:
            refs[refs.index((s, e, ids))] = (s, e, list(range(ids[0], ids[1] + 1)))
    return sorted(refs)


def _keyword(segment: str, last: bool = True) -> str | None:
    found = [m.lastgroup for m in KEYWORDS.finditer(segment)]
    return (found[-1] if last else found[0]) if found else None


def extract(text: str, n_regions: int = 99) -> list[Mention]:
    """Every physical number of the text with its quantity and SI value(s) (two for a range);
    a unitless one is read in every unit of its quantity when checked (`_readings`)."""
    refs = _region_refs(text, n_regions)
    numbers = [m for m in NUMBER.finditer(text) if not any(s <= m.start() < e for s, e, _ in refs)]
    clauses = _clauses(text)
    mentions: list[Mention] = []
    prev_end, prev_quantity, prev_clause = 0, None, None
    i = 0
    consumed = 0  # end of the last mention: digits inside its unit ("cm^3") are no numbers
    while i < len(numbers):
        first = numbers[i]
        i += 1
        if first.start() < consumed:
            continue
        clause = next(c for c in clauses if c[0] <= first.start() < c[1] or c[1] == len(text))
        if clause != prev_clause:
            prev_end, prev_quantity, prev_clause = clause[0], None, clause
        start, end = first.start(), first.end()
        unit = _unit_at(text, end)
        values, scales = [_number(first)], [None]
        window = max(clause[0], consumed, start - 12)  # never into the mention before
        before = SCALE_BEFORE.search(text[window:start])
        if before and not unit:
            scales = [before.group(1)]
            start = window + before.start(1)
        second = numbers[i] if i < len(numbers) else None
        if second is not None:  # a range: "0.41–0.48", "D 90–95", "A 95–D 10", "between 2 and 3 N"
            gap = RANGE_GAP.fullmatch(text, unit[2] if unit else end, second.start())
            between = re.search(r"(?i:between)\s*(?:[AD]\s?)?$", text[clause[0]:start])
            unit2 = _unit_at(text, second.end())
            if gap and (gap.group("word") != "and" or between) and \
                    (unit is None or unit2 is None or unit[0] == unit2[0]):
                values.append(_number(second))
                scales.append(gap.group("scale") or scales[0])
                u1, u2 = unit or unit2, unit2 or unit
                if u1:
                    values = [values[0] * u1[1], values[1] * u2[1]]
                unit = u2
                end = unit2[2] if unit2 else second.end()
                i += 1
        if len(values) == 1 and unit:
            values, end = [values[0] * unit[1]], unit[2]
        after = SCALE_AFTER.match(text, end)
        if not unit and after and not scales[0]:
            scales = [next(g for g in after.groups() if g)] * len(values)
            end = after.end()
        integer = "." not in first.group(1) and not first.group(2)
        if unit:
            quantity = unit[0]
        elif integer and COUNT_AFTER.match(text, end):
            quantity = "count"
        elif scales[0]:
            quantity = "shore"
        else:
            ahead = text[end:min(clause[1], end + 20)]
            quantity = _keyword(text[prev_end:first.start()]) or \
                (None if NUMBER.search(ahead) else _keyword(ahead, last=False)) or prev_quantity or \
                _keyword(text[clause[0]:first.start()]) or ("count" if integer else "unknown")
        prev_end = consumed = end
        if quantity in ("percent", "count"):
            continue
        prev_quantity = quantity if quantity != "unknown" else prev_quantity
        mention = Mention(start, end, text[start:end], quantity, values, scales=scales, unitless=unit is None)
        refs_before = [r for r in refs if clause[0] <= r[0] < start]
        refs_after = [r for r in refs if end <= r[0] < clause[1]]
        if refs_before:
            mention.regions = refs_before[-1][2]
        elif refs_after and not any(end <= n.start() < refs_after[0][0] for n in numbers):
            mention.regions = refs_after[0][2]  # "2.40 g/cm³ in region 1"
        mentions.append(mention)
    return mentions


def _tolerance(fact: Fact) -> float:
    if fact.quantity == "shore":
        return max(REL * (fact.value - 100 if fact.value >= 100 else fact.value), fact.step / 2)
    return max(REL * abs(fact.value), fact.step / 2) * (1 + 1e-9)


def _readings(m: Mention) -> list[tuple[str, list[float]]]:
    """(quantity, SI values) of every way the mention may be read; a bare number of unknown
    quantity as any quantity in any unit the table is quoted in."""
    if m.quantity == "shore":
        if all(m.scales):
            return [("shore", [v + (100.0 if s == "D" else 0.0) for v, s in zip(m.values, m.scales)])]
        return [("shore", [v + offset for v in m.values]) for offset in (0.0, 100.0)]
    if m.quantity == "unknown":
        return [r for q in UNITLESS for r in _readings(Mention(m.start, m.end, m.text, q, m.values, unitless=True))] + \
            _readings(Mention(m.start, m.end, m.text, "shore", m.values, scales=[None] * len(m.values)))
    if m.unitless and m.quantity in UNITLESS:
        return [(m.quantity, [v * f for v in m.values]) for f in UNITLESS[m.quantity]]
    return [(m.quantity, m.values)]


def check(text: str, table: dict[str, Any]) -> Grounding:
    """Ground every physical number of `text` in `table` (table.build_table's dict)."""
    all_facts, spreads = facts(table)
    mentions = extract(text, len(table["regions"]))
    for m in mentions:
        _ground(m, all_facts, spreads)
    return Grounding(mentions)


def _matches(value: float, quantity: str, candidates: list[Fact]) -> list[Fact]:
    return [f for f in candidates if f.quantity == quantity and abs(value - f.value) <= _tolerance(f)]


def _ground(m: Mention, all_facts: list[Fact], spreads: list[Spread]) -> None:
    if m.quantity in NOT_PREDICTED:
        m.reason = f"the table has no {m.quantity}"
        return
    allowed = (lambda f: f.region is None or f.region in m.regions) if m.regions else (lambda f: True)
    for quantity, values in _readings(m):
        found = _find(values, quantity, [f for f in all_facts if allowed(f)],
                      [s for s in spreads if not m.regions or s.region in m.regions])
        if found:
            m.grounded, m.matched = True, [f.label for f in found]
            m.flags = list(dict.fromkeys(f.flag for f in found if f.flag))
            return
    elsewhere = None
    if m.regions:  # matched another region's value: misattributed
        for quantity, values in _readings(m):
            found = _find(values, quantity, all_facts, spreads)
            if found:
                elsewhere = found[0].label
                break
    where = f"region {', '.join(map(str, m.regions))}" if m.regions else "the table"
    kind = "range" if len(m.values) == 2 else "number"
    m.reason = f"not a {kind} of {where}" + (f" (it matches {elsewhere})" if elsewhere else "")


def _find(values: list[float], quantity: str, candidates: list[Fact], spreads: list[Spread]) -> list[Fact]:
    if len(values) == 1:
        return _matches(values[0], quantity, candidates)[:1]
    lo, hi = min(values), max(values)
    for s in spreads:
        if s.quantity == quantity and s.lo.value - _tolerance(s.lo) <= lo and hi <= s.hi.value + _tolerance(s.hi):
            return [s.lo, s.hi]
    ends = [_matches(v, quantity, candidates)[:1] for v in values]
    return ends[0] + ends[1] if all(ends) else []


def mark(text: str, grounding: Grounding) -> str:
    """The text with every ungrounded number marked: "[ungrounded: 1.2 kg]"."""
    out, last = [], 0
    for m in sorted(grounding.ungrounded, key=lambda m: m.start):
        out += [text[last:m.start], f"[{NOT_IN_TABLE}: {text[m.start:m.end]}]"]
        last = m.end
    return "".join(out + [text[last:]])
