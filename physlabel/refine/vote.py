"""Majority vote per track over its (view, part) labels after the composite's corrections."""
from __future__ import annotations

import collections
from typing import Any

import numpy as np

from physlabel.material_table import MaterialTable


def vote(tracks: list[list[tuple[str, int]]], raw: dict[tuple[str, int], dict[str, Any]],
         corrections: dict[tuple[str, int], str], table: MaterialTable, *, refined: bool) -> tuple[list[dict], list[dict]]:
    """(labels, track summaries). Each member's vote is its corrected material when the
    composite corrected it, else its accepted raw answer; ties go to the larger summed
    confidence. The Shore range is the median of the winner's raw answers, or the material's
    typical range when none of them named the winner. `refined` = False labels every
    member with its own raw answer (no composite, or a failed one)."""
    labels, summaries = [], []
    for t, members in enumerate(tracks):
        votes: collections.Counter = collections.Counter()
        weight: collections.Counter = collections.Counter()
        ballots = {}
        for m in members:
            material = corrections.get(m, raw[m]["material"] if m in raw else None)
            if material is None:
                continue
            ballots[m] = material
            votes[material] += 1
            weight[material] += raw[m].get("confidence", 0.5) if m in raw and raw[m]["material"] == material else 0.5
        track_id = f"t{t}"
        if not votes:
            summaries.append({"track": track_id, "members": [list(m) for m in members], "votes": {}, "winner": None})
            continue
        ranked = sorted(votes, key=lambda k: (votes[k], weight[k]), reverse=True)
        winner = ranked[0]
        margin = (votes[winner] - (votes[ranked[1]] if len(ranked) > 1 else 0)) / sum(votes.values())
        shore = _shore_for(winner, [raw[m] for m in members if m in raw and raw[m]["material"] == winner], table)
        changed = []
        for m in members:
            # a singleton track's vote is its own (possibly corrected) label: refined only if corrected
            use_vote = refined and (len(members) > 1 or m in corrections)
            if use_vote:
                before = raw[m]["material"] if m in raw else None
                labels.append({"view": m[0], "part": m[1], "material": winner, **shore, "refined": True, "track": track_id})
                if before != winner:
                    changed.append({"view": m[0], "part": m[1], "from": before, "to": winner})
            elif m in raw:
                a = raw[m]
                labels.append({"view": m[0], "part": m[1], "material": a["material"], "shore_scale": a["shore_scale"],
                               "shore_min": a["shore_min"], "shore_max": a["shore_max"], "refined": False, "track": track_id})
        summaries.append({"track": track_id, "members": [list(m) for m in members], "votes": dict(votes),
                          "winner": winner, "margin": round(margin, 4), "changed": changed,
                          "corrected": [list(m) for m in members if m in corrections]})
    return labels, summaries


def _shore_for(material: str, answers: list[dict[str, Any]], table: MaterialTable) -> dict[str, Any]:
    if answers:
        scales = collections.Counter(a["shore_scale"] for a in answers)
        scale = scales.most_common(1)[0][0]
        same = [a for a in answers if a["shore_scale"] == scale]
        return {"shore_scale": scale, "shore_min": int(np.median([a["shore_min"] for a in same])),
                "shore_max": int(np.median([a["shore_max"] for a in same]))}
    m = table[material]
    return {"shore_scale": m.shore.scale, "shore_min": int(round(m.shore.min)), "shore_max": int(round(m.shore.max))}
