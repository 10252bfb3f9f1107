"""Answer constraints that cannot run away: the compact JSON form of an answer schema as a
regular expression (vLLM) or a GBNF grammar (llama.cpp), and the answer's longest length.

Schema-guided decoding leaves the whitespace between JSON tokens free, and a weak or
random model fills it with newlines and tabs until the token budget ends (xgrammar's
`any_whitespace` default; seen here with vLLM and a random Qwen2.5-VL: 50 of 50 answers
cut off). The compact form has no free whitespace, and every field has a bounded
length, so an answer ends with `finish_reason: stop` whatever the model prefers.

Only the schema subset our answers use is supported: objects whose properties are all
required (in schema order), string enums, integers with both bounds, numbers in [0, 1],
and arrays of such objects with `maxItems`. What JSON Schema cannot say, the constraint
can: `ORDERED` pairs of consecutive integer fields (shore_min <= shore_max).
"""
from __future__ import annotations

import functools
import json
from typing import Any, Callable, Union

CONFIDENCE_DECIMALS = 3  # "0.875": finer than any model's calibration
ORDERED = (("shore_min", "shore_max"),)  # (a, b): b is never below a

# A digit pattern: a sequence of items, each a fixed digit "7" or a class (lo, hi) of digits.
Digits = list[Union[str, tuple[int, int]]]

_REGEX_SPECIAL = set("\\.^$|?*+()[]{}")


def _regex_literal(text: str) -> str:
    return "".join("\\" + c if c in _REGEX_SPECIAL else c for c in text)


def _same_length(a: str, b: str) -> list[Digits]:
    """Digit patterns covering exactly the integers a..b, both of the same length."""
    if a == b:
        return [list(a)]
    i = next(k for k in range(len(a)) if a[k] != b[k])
    prefix: Digits = list(a[:i])
    rest_a, rest_b, da, db = a[i + 1:], b[i + 1:], int(a[i]), int(b[i])
    tail: Digits = [(0, 9)] * len(rest_a)
    low_full, high_full = set(rest_a) <= {"0"}, set(rest_b) <= {"9"}
    out: list[Digits] = []
    if not low_full:  # a's own leading digit, from a up to a[i]99..9
        out += [prefix + [a[i]] + p for p in _same_length(rest_a, "9" * len(rest_a))]
    start, end = (da if low_full else da + 1), (db if high_full else db - 1)
    if start <= end:
        out.append(prefix + [(start, end) if start != end else str(start)] + tail)
    if not high_full:
        out += [prefix + [b[i]] + p for p in _same_length("0" * len(rest_b), rest_b)]
    return out


def integer_patterns(lo: int, hi: int) -> list[Digits]:
    """Digit patterns matching exactly the decimal integers lo..hi (0 <= lo <= hi), longest first."""
    if not 0 <= lo <= hi:
        raise ValueError("only non-negative integer ranges can be constrained")
    out: list[Digits] = []
    for length in range(len(str(hi)), len(str(lo)) - 1, -1):
        a, b = max(lo, 10 ** (length - 1) if length > 1 else 0), min(hi, 10 ** length - 1)
        if a <= b:
            out += _same_length(str(a), str(b))
    return out


def _regex_digits(p: Digits) -> str:
    return "".join(d if isinstance(d, str) else "[0-9]" if d == (0, 9) else f"[{d[0]}-{d[1]}]" for d in p)


def _gbnf_digits(p: Digits) -> str:
    return " ".join(json.dumps(d) if isinstance(d, str) else f"[{d[0]}-{d[1]}]" for d in p)


def _bounds(node: dict[str, Any]) -> tuple[int, int]:
    lo, hi = node.get("minimum"), node.get("maximum")
    if lo is None or hi is None:
        raise ValueError("integers need both bounds to be constrained")
    return int(lo), int(hi)


def _check_number(node: dict[str, Any]) -> None:
    if node.get("minimum") != 0 or node.get("maximum") != 1:
        raise ValueError("only numbers in [0, 1] can be constrained")


def _fields(node: dict[str, Any]) -> list[tuple[str, dict[str, Any]] | tuple[str, dict[str, Any], str, dict[str, Any]]]:
    """The object's properties in order, an ORDERED pair as one 4-tuple field."""
    props = node.get("properties", {})
    if set(node.get("required", [])) != set(props):
        raise ValueError("every property must be required to be constrained")
    items, out, k = list(props.items()), [], 0
    while k < len(items):
        name, sub = items[k]
        if k + 1 < len(items) and (name, items[k + 1][0]) in ORDERED:
            out.append((name, sub, *items[k + 1]))
            k += 2
        else:
            out.append((name, sub))
            k += 1
    return out


def _render(schema: dict[str, Any], *, alt: Callable[[list[str]], str], lit: Callable[[str], str],
            seq: Callable[[list[str]], str], digits: Callable[[Digits], str], number: str,
            array: Callable[[str, int], str]) -> str:
    """One walk over the schema for both notations (regex and GBNF differ in their leaves)."""
    def walk(node: dict[str, Any]) -> str:
        kind = node.get("type")
        if "enum" in node:
            return alt([lit(json.dumps(v)) for v in node["enum"]])
        if kind == "integer":
            return alt([digits(p) for p in integer_patterns(*_bounds(node))])
        if kind == "number":
            _check_number(node)
            return number
        if kind == "object":
            parts = []
            for i, field in enumerate(_fields(node)):
                key = lit(("," if i else "") + json.dumps(field[0]) + ":")
                if len(field) == 2:
                    parts += [key, walk(field[1])]
                    continue
                (lo, hi), (lo2, hi2) = _bounds(field[1]), _bounds(field[3])
                second = lit("," + json.dumps(field[2]) + ":")
                pairs = [seq([lit(str(v)), second, alt([digits(p) for p in integer_patterns(max(v, lo2), hi2)])])
                         for v in range(hi, lo - 1, -1) if max(v, lo2) <= hi2]
                parts += [key, alt(pairs)]
            return seq([lit("{")] + parts + [lit("}")])
        if kind == "array":
            return array(walk(node["items"]), int(node["maxItems"]))
        raise ValueError(f"cannot constrain schema type {kind!r}")
    return walk(schema)


def _per_schema(build: Callable[[dict[str, Any]], Any]) -> Callable[[dict[str, Any]], Any]:
    """Memoised by the schema's canonical JSON: building a regex or grammar takes
    milliseconds, and every request of a stage carries the same schema."""
    built: dict[str, Any] = {}

    @functools.wraps(build)
    def cached(schema: dict[str, Any]) -> Any:
        key = json.dumps(schema, sort_keys=True)
        if key not in built:
            if len(built) >= 256:  # a bound, for a process that sees many vocabularies
                built.clear()
            built[key] = build(schema)
        return built[key]
    return cached


@_per_schema
def compact_regex(schema: dict[str, Any]) -> str:
    """A regular expression that matches exactly the compact JSON answers of `schema`."""
    n = CONFIDENCE_DECIMALS
    return _render(
        schema, alt=lambda xs: "(" + "|".join(xs) + ")", lit=_regex_literal, seq="".join, digits=_regex_digits,
        number=f"(0(\\.[0-9]{{1,{n}}})?|1(\\.0{{1,{n}}})?)",
        array=lambda item, most: "\\[" + (f"({item}(,{item}){{0,{most - 1}}})?" if most > 0 else "") + "\\]")


@_per_schema
def gbnf(schema: dict[str, Any]) -> str:
    """A llama.cpp GBNF grammar (one rule, `root`) for the compact JSON answers of `schema`.
    The array length is bounded by max_tokens, not the grammar (older parsers lack {m,n})."""
    n = CONFIDENCE_DECIMALS
    digit_tail = " ".join(["[0-9]"] + ["[0-9]?"] * (n - 1))
    zero_tail = " ".join(['"0"'] + ['"0"?'] * (n - 1))
    body = _render(
        schema, alt=lambda xs: "(" + " | ".join(xs) + ")", lit=json.dumps, seq=" ".join, digits=_gbnf_digits,
        number=f'("0" ("." {digit_tail})? | "1" ("." {zero_tail})?)',
        array=lambda item, most: f'"[" ({item} ("," {item})*)? "]"')
    return f"root ::= {body}\n"


def max_answer_chars(schema: dict[str, Any]) -> int:
    """The length of the longest compact answer `schema` allows."""
    kind = schema.get("type")
    if "enum" in schema:
        return max(len(json.dumps(v)) for v in schema["enum"])
    if kind == "integer":
        return len(str(_bounds(schema)[1]))
    if kind == "number":
        return 2 + CONFIDENCE_DECIMALS
    if kind == "object":
        props = list(schema.get("properties", {}).items())
        return 2 + (len(props) - 1) + sum(len(json.dumps(k)) + 1 + max_answer_chars(s) for k, s in props)
    if kind == "array":
        most = int(schema["maxItems"])
        return 2 + most * max_answer_chars(schema["items"]) + max(most - 1, 0)
    raise ValueError(f"cannot constrain schema type {kind!r}")


@_per_schema
def token_budget(schema: dict[str, Any]) -> int:
    """max_tokens for an answer of `schema`: a token is at least one character of the
    compact form, plus room for the end-of-turn token(s)."""
    return max_answer_chars(schema) + 8
