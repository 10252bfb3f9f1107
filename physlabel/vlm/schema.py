"""Answer schemas and strict client-side validation (servers' structured output is not trusted)."""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

ACCEPTED, LOW_CONFIDENCE, INVALID, ERROR = "accepted", "low_confidence", "invalid", "error"


def part_schema(vocabulary: list[str]) -> dict[str, Any]:
    """JSON schema of one part answer (enforced again client-side by validate_part_answer)."""
    shore: dict[str, Any] = {"type": "integer", "minimum": 0, "maximum": 100}
    return {
        "type": "object",
        "properties": {
            "material": {"type": "string", "enum": list(vocabulary)},
            "shore_scale": {"type": "string", "enum": ["A", "D"]},
            "shore_min": shore, "shore_max": dict(shore),
            "confidence": {"type": "number", "minimum": 0, "maximum": 1},
        },
        "required": ["material", "shore_scale", "shore_min", "shore_max", "confidence"],
        "additionalProperties": False,
    }


@dataclass(frozen=True)
class Validated:
    status: str  # accepted | low_confidence | invalid
    answer: dict[str, Any] | None  # the clean fields when the answer parsed
    error: str | None = None


def parse_json_text(text: str) -> Any:
    """JSON from a model's answer; tolerates a ```json fence, nothing else."""
    t = text.strip()
    if t.startswith("```"):
        t = t.strip("`")
        t = t[4:] if t.lower().startswith("json") else t
    return json.loads(t)


def validate_part_answer(text: str, vocabulary: list[str], min_confidence: float) -> Validated:
    """Validate one answer against the part schema. Never coerces: a wrong value is invalid."""
    try:
        obj = parse_json_text(text)
    except (json.JSONDecodeError, TypeError) as exc:
        return Validated(INVALID, None, f"not JSON ({exc.msg if hasattr(exc, 'msg') else exc})")
    if not isinstance(obj, dict):
        return Validated(INVALID, None, "answer is not a JSON object")
    missing = [k for k in ("material", "shore_scale", "shore_min", "shore_max", "confidence") if k not in obj]
    if missing:
        return Validated(INVALID, None, f"missing field(s): {', '.join(missing)}")
    material, scale = obj["material"], obj["shore_scale"]
    lo, hi, conf = obj["shore_min"], obj["shore_max"], obj["confidence"]
    if material not in vocabulary:
        return Validated(INVALID, None, f"material {material!r} is not in the vocabulary")
    if scale not in ("A", "D"):
        return Validated(INVALID, None, f"shore_scale {scale!r} is not A or D")
    for name, v in (("shore_min", lo), ("shore_max", hi)):
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 100:
            return Validated(INVALID, None, f"{name} {v!r} is not an integer 0-100")
    if lo > hi:
        return Validated(INVALID, None, f"shore_min {lo} > shore_max {hi}")
    if isinstance(conf, bool) or not isinstance(conf, (int, float)) or not math.isfinite(conf) or not 0 <= conf <= 1:
        return Validated(INVALID, None, f"confidence {conf!r} is not a number 0-1")
    clean = {"material": material, "shore_scale": scale, "shore_min": lo, "shore_max": hi, "confidence": float(conf)}
    return Validated(ACCEPTED if conf >= min_confidence else LOW_CONFIDENCE, clean)
