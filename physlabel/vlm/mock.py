"""A mock vision-language model: no weights, deterministic for a seed. Every answer it gives
is marked as a mock in the records.

With ground truth (hints["truth"]) it answers the true material, except that with
probability `noise` it answers a plausible wrong one (steel for aluminum, leather for
fabric, ...). That makes it the instrument for measuring what cross-view refinement buys.
Without ground truth it answers by a simple colour rule. On the refine task it reports
the labels that disagree with the truth, missing each with probability `refine_noise`.
On the ask and describe tasks it answers from the region table in hints["table"]
(physlabel.ask.mock_answers), stating an invented mass with probability `invent`.

Independent wrong answers per view are a cross-view vote's best case. With
`noise_correlation` c, each query answer follows with probability c one draw shared by all
views of its ground-truth part (keyed by object, true material and true Shore reading, which
the query hints carry): right in all of them or wrong with the same material in all of
them; otherwise it draws on its own. The share of wrong answers stays `noise`.
"""
from __future__ import annotations

import colorsys
import hashlib
import json
from typing import Any

import numpy as np

from physlabel.material_table import MaterialTable, load_table
from physlabel.vlm.base import Completion, VLMRequest

# Materials that look alike in product photos: the wrong answers a real model gives.
LOOKALIKES = {
    "wood": ["paper", "plastic", "leather"], "steel": ["aluminum", "plastic"],
    "aluminum": ["steel", "plastic"], "plastic": ["ceramic", "rubber", "glass", "wood"],
    "rubber": ["plastic", "foam", "leather"], "foam": ["fabric", "rubber"],
    "fabric": ["leather", "foam", "paper"], "leather": ["fabric", "plastic", "rubber"],
    "glass": ["plastic", "ceramic"], "ceramic": ["plastic", "stone", "glass"],
    "stone": ["ceramic", "plastic"], "paper": ["wood", "fabric", "plastic"],
}


class MockBackend:
    name = "mock"
    identity_options = ("noise", "refine_noise", "seed", "low_confidence_rate", "noise_correlation")  # base.backend_identity

    def __init__(self, *, table: MaterialTable | None = None, noise: float = 0.0, refine_noise: float = 0.05,
                 low_confidence_rate: float = 0.03, seed: int = 0, model: str = "mock-vlm", invent: float = 0.0,
                 noise_correlation: float = 0.0):
        if not all(0 <= x <= 1 for x in (noise, refine_noise, invent, noise_correlation)):
            raise ValueError("noise must lie in [0, 1]")
        self.noise_correlation = noise_correlation  # query: share of answers drawn once per ground-truth part
        self.invent = invent  # ask/describe: probability of an answer that states a number not in the table
        self.table = table or load_table()
        self.noise, self.refine_noise = noise, refine_noise
        self.low_confidence_rate = low_confidence_rate
        self.seed = seed
        self.model = model
        self.concurrency = 1

    def params(self) -> dict[str, Any]:
        return {"noise": self.noise, "refine_noise": self.refine_noise, "seed": self.seed,
                "low_confidence_rate": self.low_confidence_rate, "noise_correlation": self.noise_correlation}

    def cache_extras(self, request: VLMRequest) -> Any:
        """The mock answers from its hints (truth, item key), so they belong in the cache key."""
        extras = json.loads(json.dumps(request.hints, sort_keys=True, default=str))
        return {**extras, "invent": self.invent} if self.invent else extras  # keys without it stay as they were

    def _rng(self, task: str, key: str) -> np.random.Generator:
        digest = hashlib.sha1(f"{self.seed}|{task}|{key}".encode()).hexdigest()
        return np.random.default_rng(int(digest[:16], 16))

    def complete(self, request: VLMRequest) -> Completion:
        if request.task in ("ask", "describe"):
            from physlabel.ask.mock_answers import mock_answer

            turns = json.dumps([request.messages, request.prompt])  # a retry or a later turn draws anew
            text = mock_answer(request, self._rng(request.task, f"{request.hints.get('key')}|{turns}"), self.invent)
        elif request.task == "refine":
            text = json.dumps({"corrections": self._refine(request.hints)})
        else:
            text = json.dumps(self._query(request.hints))
        return Completion(text=text, usage={"prompt_tokens": 0, "completion_tokens": 0}, mock=True)

    def _wrong(self, truth: str, rng: np.random.Generator) -> str:
        options = [m for m in LOOKALIKES.get(truth, []) if m in self.table.by_name] or \
                  [m for m in self.table.names if m != truth]
        return options[int(rng.integers(len(options)))]

    def _query(self, hints: dict[str, Any]) -> dict[str, Any]:
        rng = self._rng("query", str(hints.get("key", "")))
        truth = hints.get("truth")
        if truth in self.table.by_name:
            draw = rng
            if self.noise_correlation and rng.random() < self.noise_correlation:
                part = f"{str(hints.get('key', '')).split('/')[0]}|{truth}|{hints.get('truth_shore')}"
                draw = self._rng("query-part", part)  # the same draw in every view of the part
            wrong = draw.random() < self.noise
            material = self._wrong(truth, draw) if wrong else truth
            confidence = rng.uniform(0.5, 0.9) if wrong else rng.uniform(0.6, 0.98)
        else:
            material, confidence = colour_rule(hints.get("mean_rgb", (128, 128, 128))), 0.6
        if rng.random() < self.low_confidence_rate:
            confidence = rng.uniform(0.1, 0.45)
        m = self.table[material]
        lo, hi = m.shore.min, m.shore.max
        truth_shore = hints.get("truth_shore")
        if material == truth and truth_shore is not None and hints.get("truth_scale") == m.shore.scale:
            lo, hi = max(0.0, truth_shore - 5), min(100.0, truth_shore + 5)
        return {"material": material, "shore_scale": m.shore.scale, "shore_min": int(round(lo)),
                "shore_max": int(round(hi)), "confidence": round(float(confidence), 3)}

    def _refine(self, hints: dict[str, Any]) -> list[dict[str, Any]]:
        out = []
        for label in hints.get("labels", []):
            truth = label.get("truth")
            if truth is None or label.get("material") == truth:
                continue
            rng = self._rng("refine", f"{hints.get('key')}|{label['view']}|{label['part']}")
            if rng.random() >= self.refine_noise:
                out.append({"view": label["view"], "part": label["part"], "material": truth})
        return out


def colour_rule(mean_rgb) -> str:
    """A crude guess from a part's mean colour (the mock's answer when there is no truth)."""
    r, g, b = (float(c) / 255.0 for c in mean_rgb)
    h, s, v = colorsys.rgb_to_hsv(r, g, b)
    if v < 0.25:
        return "rubber"
    if s < 0.12:
        return "ceramic" if v > 0.85 else "steel" if v > 0.5 else "stone"
    if 15 / 360 <= h <= 45 / 360 and s > 0.25:
        return "wood"
    return "plastic"
