"""What the review pages show, read from the workspace records only (never a model call).

Per (view, part) of an object: every label it was given and by whom (the query's answer,
the composite correction, the track's vote, a person), the label the shards get
(labels.part_labels with human=True, as rasterize reads it), and how doubtful it is. The
queue orders parts by that doubt: no label first, then stale human labels, low
confidence, views of one track that disagree, labels changed by the vote or the
composite correction. Parts a person corrected go last.
"""
from __future__ import annotations

import collections
from dataclasses import dataclass, field
from typing import Any

from physlabel.errors import ItemError
from physlabel.labels import ACCEPTED, part_labels, resolve_source
from physlabel.review.corrections import HUMAN, read_corrections
from physlabel.shards import material_rgb
from physlabel.workspace import Workspace

LOW_CONFIDENCE = 0.6  # below this an accepted answer is still doubtful


@dataclass
class PartInfo:
    view: str
    part: int
    track: str | None = None
    answer: dict[str, Any] | None = None  # the query record's answer, any status
    composite: str | None = None  # the material the composite correction gave it
    vote: dict[str, Any] | None = None  # the track's votes, winner, margin
    refined: dict[str, Any] | None = None  # refine.json's label
    human: dict[str, Any] | None = None  # the correction (with "stale": why or None)
    final: dict[str, Any] | None = None  # what the shards get: material, shore range, source
    doubt: float = 0.0  # the queue's order: corrected parts last
    model_doubt: float = 0.0  # the same without people's corrections: a stable order on the object page
    reasons: list[str] = field(default_factory=list)

    @property
    def key(self) -> str:
        return f"{self.view}:{self.part}"


def materials_info(ws: Workspace) -> list[dict[str, Any]]:
    """Name, id, colour and typical Shore range of every material, in table order."""
    return [{"name": m.name, "id": m.id, "colour": "#%02x%02x%02x" % material_rgb(m.id),
             "shore": {"scale": m.shore.scale, "min": int(round(m.shore.min)), "max": int(round(m.shore.max))}}
            for m in ws.materials]


def _final_labels(ws: Workspace, object_id: str) -> tuple[dict, str | None]:
    """The labels rasterize would paint (auto source, people's corrections winning), and
    why there are none when the model's labels cannot be used."""
    try:
        source = resolve_source(ws, object_id, "auto")
        return part_labels(ws, object_id, source, human=True), None
    except ItemError as exc:
        return {}, str(exc)


def object_parts(ws: Workspace, object_id: str) -> tuple[list[PartInfo], str | None]:
    """Every part the records know for one object, with its provenance and doubt, in
    view then part order; and a note when the model's labels are unusable (refine failed)."""
    query = ws.read_record("query", object_id) or {}
    refine = ws.read_record("refine", object_id) or {}
    segment = ws.read_record("segment", object_id) or {}
    parts: dict[tuple[str, int], PartInfo] = {}

    def get(view: str, part: int) -> PartInfo:
        return parts.setdefault((view, int(part)), PartInfo(view, int(part)))

    for name, entry in (segment.get("views") or {}).items():
        for info in (entry.get("info") or []) if entry.get("status") == "ok" else []:
            get(name, info["id"])
    for a in query.get("answers", []):
        get(a["view"], a["part"]).answer = a
    for c in (refine.get("composite") or {}).get("corrections", []):
        get(c["view"], c["part"]).composite = c["material"]
    for label in refine.get("labels", []):
        p = get(label["view"], label["part"])
        p.refined, p.track = label, label.get("track")
    for summary in refine.get("tracks", []):
        for view, part in summary.get("members", []):
            p = get(view, part)
            p.track = summary["track"]
            if len(summary["members"]) > 1:
                p.vote = {k: summary.get(k) for k in ("votes", "winner", "margin")} | {"members": len(summary["members"])}
    for c in read_corrections(ws, object_id):
        get(c.view, c.part).human = {**c.as_record(), "stale": c.stale}
    final, note = _final_labels(ws, object_id)
    model = {key for key, label in final.items() if label.source != HUMAN}
    if any(label.source == HUMAN for label in final.values()):  # what the model alone gave those parts
        model |= set(part_labels(ws, object_id, resolve_source(ws, object_id, "auto")))
    for key, label in final.items():
        if key in parts or label.source == HUMAN:
            get(*key).final = {"material": label.material, "shore_scale": label.shore_scale, "source": label.source,
                               "shore": label.shore}
    for (view, part), p in parts.items():
        if p.final is not None:
            rng = p.human if p.final["source"] == HUMAN else p.refined if p.refined else p.answer
            if rng:
                p.final.update(shore_min=rng.get("shore_min"), shore_max=rng.get("shore_max"))
        _doubt(p, (view, part) in model)
    return [parts[k] for k in sorted(parts)], note


def _doubt(p: PartInfo, model_labelled: bool) -> None:
    """Score and name the reasons to look at a part (higher = look first)."""
    score, reasons = 0.0, []
    answer = p.answer or {}
    confidence = answer.get("confidence")
    if not model_labelled:
        score += 4
        reasons.append("no label" if answer.get("status") in (None, ACCEPTED) else f"no label ({answer['status']})")
    if confidence is not None and (answer.get("status") != ACCEPTED or confidence < LOW_CONFIDENCE):
        score += 2 * (1 - float(confidence))
        reasons.append(f"low confidence {float(confidence):.2f}")
    if p.vote and len(p.vote.get("votes") or {}) > 1:
        score += 1 + (1 - float(p.vote.get("margin") or 0))
        reasons.append("views disagree")
    raw_material = answer.get("material") if answer.get("status") == ACCEPTED else None
    if p.composite and p.composite != raw_material:
        score += 1
        reasons.append("changed by composite correction")
    elif p.refined and p.refined.get("refined") and raw_material and p.refined["material"] != raw_material:
        score += 1
        reasons.append("changed by vote")
    if confidence is not None:
        score += 0.1 * (1 - float(confidence))  # among equals, the less sure first
    p.model_doubt = round(score, 4)
    if p.human and p.human.get("stale") is None:
        p.doubt, p.reasons = -1.0, ["corrected", *reasons]
    elif p.human:
        p.doubt, p.reasons = round(score + 3, 4), ["human label stale", *reasons]
    else:
        p.doubt, p.reasons = p.model_doubt, reasons


def queue(ws: Workspace) -> list[dict[str, Any]]:
    """Every part of the workspace, most doubtful first."""
    rows = []
    for object_id in ws.object_ids():
        for p in object_parts(ws, object_id)[0]:
            rows.append({"object_id": object_id, "view": p.view, "part": p.part, "key": p.key, "doubt": p.doubt,
                         "reasons": p.reasons, "material": (p.final or {}).get("material"),
                         "source": (p.final or {}).get("source"),
                         "confidence": (p.answer or {}).get("confidence")})
    rows.sort(key=lambda r: (-r["doubt"], r["object_id"], r["view"], r["part"]))
    return rows


def summary(ws: Workspace) -> dict[str, Any]:
    """Figures for the summary page: material distribution, confidence histogram,
    agreement per material within tracks, and the corrections made so far."""
    distribution: collections.Counter = collections.Counter()
    confidences = [0] * 10
    agree: dict[str, list[int]] = collections.defaultdict(lambda: [0, 0])
    corrections: collections.Counter = collections.Counter()
    changes: collections.Counter = collections.Counter()
    recent, stale = [], 0
    parts_total = 0
    for object_id in ws.object_ids():
        infos, _ = object_parts(ws, object_id)
        parts_total += len(infos)
        for p in infos:
            distribution[(p.final or {}).get("material") or "(no label)"] += 1
            a = p.answer or {}
            if a.get("confidence") is not None and a.get("status") in (ACCEPTED, "low_confidence"):
                confidences[min(9, int(float(a["confidence"]) * 10))] += 1
            if p.human:
                if p.human.get("stale"):
                    stale += 1
                    continue
                corrections[p.human["material"]] += 1
                before = (p.human.get("before") or {}).get("material") or "(no label)"
                changes[(before, p.human["material"])] += 1
                recent.append({"object_id": object_id, "key": p.key, **p.human})
        refine = ws.read_record("refine", object_id) or {}
        raw = {(a["view"], int(a["part"])): a["material"] for a in (ws.read_record("query", object_id) or {}).get("answers", [])
               if a.get("status") == ACCEPTED}
        for t in refine.get("tracks", []):
            if len(t.get("members", [])) > 1 and t.get("winner"):
                votes = [raw.get((v, int(q))) for v, q in t["members"] if (v, int(q)) in raw]
                agree[t["winner"]][0] += sum(m == t["winner"] for m in votes)
                agree[t["winner"]][1] += len(votes)
    recent.sort(key=lambda r: r.get("time") or "", reverse=True)
    return {"parts": parts_total, "distribution": dict(distribution.most_common()), "confidence_bins": confidences,
            "agreement": {m: {"agree": a, "votes": n, "share": a / n if n else None} for m, (a, n) in sorted(agree.items())},
            "corrections": {"total": sum(corrections.values()), "stale": stale, "by_material": dict(corrections.most_common()),
                            "changes": [{"from": f, "to": t, "count": n} for (f, t), n in changes.most_common()],
                            "recent": recent[:20]}}
