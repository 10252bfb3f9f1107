"""Answer constraints that cannot run away: the compact JSON form of an answer schema as a
regular expression (vLLM) or a GBNF grammar (llama.cpp), and the answer's longest length.

Schema-guided decoding leaves the whitespace between JSON tokens free, and a weak or
random model fills it with newlines and tabs until the token budget ends (xgrammar's
`any_whitespace` default; seen here with vLLM and a random Qwen2.5-VL: 10 of 10 answers
cut off). The compact form has no free whitespace, and every field has a bounded
length, so an answer ends with `finish_reason: stop` whatever the model prefers.

Only the schema subset our answers use is supported: objects whose properties are all
required (in schema order), string enums, integers with both bounds, numbers in [0, 1],
and arrays of such objects with `maxItems`.
"""
from __future__ import annotations

import json
from typing import Any

CONFIDENCE_DECIMALS = 3  # "0.875": finer than any model's calibration
_MAX_ENUMERATED_INTEGERS = 2000

_REGEX_SPECIAL = set("\\.^$|?*+()[]{}")


def _regex_literal(text: str) -> str:
    return "".join("\\" + c if c in _REGEX_SPECIAL else c for c in text)


def _integers(node: dict[str, Any]) -> list[str]:
    lo, hi = node.get("minimum"), node.get("maximum")
    if lo is None or hi is None or hi - lo > _MAX_ENUMERATED_INTEGERS:
        raise ValueError("integers need both bounds, and a small range, to be constrained")
    return [str(v) for v in range(int(hi), int(lo) - 1, -1)]  # longest first


def _check_number(node: dict[str, Any]) -> None:
    if node.get("minimum") != 0 or node.get("maximum") != 1:
        raise ValueError("only numbers in [0, 1] can be constrained")


def _properties(node: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    props = node.get("properties", {})
    if set(node.get("required", [])) != set(props):
        raise ValueError("every property must be required to be constrained")
    return list(props.items())


def compact_regex(schema: dict[str, Any]) -> str:
    """A regular expression that matches exactly the compact JSON answers of `schema`."""
    kind = schema.get("type")
    if "enum" in schema:
        return "(" + "|".join(_regex_literal(json.dumps(v)) for v in schema["enum"]) + ")"
    if kind == "integer":
        return "(" + "|".join(_integers(schema)) + ")"
    if kind == "number":
        _check_number(schema)
        return f"(0(\\.[0-9]{{1,{CONFIDENCE_DECIMALS}}})?|1(\\.0{{1,{CONFIDENCE_DECIMALS}}})?)"
    if kind == "object":
        fields = [_regex_literal(json.dumps(name)) + ":" + compact_regex(sub) for name, sub in _properties(schema)]
        return "\\{" + ",".join(fields) + "\\}"
    if kind == "array":
        item, most = compact_regex(schema["items"]), int(schema["maxItems"])
        return "\\[" + (f"({item}(,{item}){{0,{most - 1}}})?" if most > 0 else "") + "\\]"
    raise ValueError(f"cannot constrain schema type {kind!r}")


def gbnf(schema: dict[str, Any]) -> str:
    """A llama.cpp GBNF grammar for the compact JSON answers of `schema` (rule `root`)."""
    rules: dict[str, str] = {}

    def lit(text: str) -> str:
        return json.dumps(text)  # a GBNF string literal uses JSON's escapes

    def rule(node: dict[str, Any], name: str) -> str:
        kind = node.get("type")
        if "enum" in node:
            body = " | ".join(lit(json.dumps(v)) for v in node["enum"])
        elif kind == "integer":
            body = " | ".join(lit(v) for v in _integers(node))
        elif kind == "number":
            _check_number(node)
            digits = " ".join(["[0-9]"] + ["[0-9]?"] * (CONFIDENCE_DECIMALS - 1))
            zeros = " ".join(['"0"'] + ['"0"?'] * (CONFIDENCE_DECIMALS - 1))
            body = f'"0" ("." {digits})? | "1" ("." {zeros})?'
        elif kind == "object":
            parts = []
            for i, (key, sub) in enumerate(_properties(node)):
                parts.append(lit(("," if i else "") + json.dumps(key) + ":") + " " + rule(sub, f"{name}-{key.replace('_', '-')}"))
            body = lit("{") + " " + " ".join(parts) + " " + lit("}")
        elif kind == "array":
            item = rule(node["items"], f"{name}-item")
            body = lit("[") + f" ({item} ({lit(',')} {item})*)? " + lit("]")  # length bounded by max_tokens
        else:
            raise ValueError(f"cannot constrain schema type {kind!r}")
        rules[name] = body
        return name

    rule(schema, "root")
    return "\n".join(f"{name} ::= {body}" for name, body in reversed(rules.items())) + "\n"


def max_answer_chars(schema: dict[str, Any]) -> int:
    """The length of the longest compact answer `schema` allows."""
    kind = schema.get("type")
    if "enum" in schema:
        return max(len(json.dumps(v)) for v in schema["enum"])
    if kind == "integer":
        return max(len(v) for v in _integers(schema))
    if kind == "number":
        return 2 + CONFIDENCE_DECIMALS
    if kind == "object":
        props = _properties(schema)
        return 2 + (len(props) - 1) + sum(len(json.dumps(k)) + 1 + max_answer_chars(s) for k, s in props)
    if kind == "array":
        most = int(schema["maxItems"])
        return 2 + most * max_answer_chars(schema["items"]) + max(most - 1, 0)
    raise ValueError(f"cannot constrain schema type {kind!r}")


def token_budget(schema: dict[str, Any]) -> int:
    """max_tokens for an answer of `schema`: a token is at least one character of the
    compact form, plus room for the end-of-turn token(s)."""
    return max_answer_chars(schema) + 8
