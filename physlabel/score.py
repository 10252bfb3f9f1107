"""`physlabel score`: what can be scored so far against the source's ground truth.

Each scorer returns one section of the report (or None when its inputs are missing);
later stages add scorers to SCORERS. JSON keys: docs/scoring.md.
"""
from __future__ import annotations

import collections
from typing import Any, Callable

import numpy as np

from physlabel.errors import ItemError, UserError
from physlabel.imageio import read_label_png
from physlabel.labels import majority_gt_material, part_labels, view_part_map
from physlabel.metrics import MetricAccumulator
from physlabel.shards import decode_row, iter_rows, shard_files
from physlabel.stages.rasterize import PhysicsCache, paint_view
from physlabel.workspace import Workspace

MIN_OVERLAP_IOU = 0.5  # a ground-truth part is "found" when some predicted part reaches this IoU


def _gt_views(ws: Workspace):
    """(object_id, record, view entry, gt part map) for every view with ground truth."""
    for object_id in ws.object_ids():
        record = ws.object_record(object_id)
        if not record.get("gt"):
            continue
        for view in record["views"]:
            if view.get("gt_parts"):
                yield object_id, record, view, read_label_png(ws.object_file(object_id, view["gt_parts"]))


def score_segmentation(ws: Workspace) -> dict[str, Any] | None:
    """Mean best-match IoU of ground-truth parts; over- and under-segmentation counts."""
    ious, over, under, views, gt_parts, pred_parts = [], 0, 0, 0, 0, 0
    fg_ious, failed, pure, with_material = [], 0, 0, 0
    failed_objects = ws.failures("segment")
    for object_id, record, view, gt in _gt_views(ws):
        try:
            fg, pred = view_part_map(ws, object_id, view, "raw")
        except ItemError:
            if ws.has_record("segment", object_id) or object_id in failed_objects:
                failed += 1  # a view segment failed (no foreground): foreground IoU 0
                fg_ious.append(0.0)
            continue
        views += 1
        fg_ious.append(float((fg & (gt > 0)).sum() / max((fg | (gt > 0)).sum(), 1)))
        gt_ids = [g for g in np.unique(gt) if g > 0]
        pred_ids = [p for p in np.unique(pred) if p > 0]
        pred_parts += len(pred_ids)
        n_pure, n_material = _material_purity(gt, pred, record)
        pure += n_pure
        with_material += n_material
        # Contingency table of pixel counts between ground-truth and predicted ids.
        n_gt, n_pred = int(gt.max()) + 1, int(pred.max()) + 1
        joint = np.bincount(gt.ravel().astype(np.int64) * n_pred + pred.ravel(), minlength=n_gt * n_pred).reshape(n_gt, n_pred)
        area_gt, area_pred = joint.sum(1), joint.sum(0)
        for g in gt_ids:
            inter = joint[g, 1:]
            union = area_gt[g] + area_pred[1:] - inter
            iou = inter / np.maximum(union, 1)
            ious.append(float(iou.max()) if iou.size else 0.0)
            # under-segmentation: this part's best predicted part mostly covers other parts too
            gt_parts += 1
        for p in pred_ids:
            share = joint[1:, p] / max(area_pred[p], 1)
            if share.size and (share > 0.2).sum() > 1:
                under += 1
        for g in gt_ids:
            share = joint[g, 1:] / max(area_gt[g], 1)
            if (share > 0.2).sum() > 1:
                over += 1
    if not views:
        return None
    ious_arr = np.asarray(ious)
    return {"views": views, "gt_parts": gt_parts, "mean_best_iou": float(ious_arr.mean()) if ious else None,
            "found_at_iou_0.5": float((ious_arr >= MIN_OVERLAP_IOU).mean()) if ious else None,
            "over_segmented_gt_parts": over, "under_segmented_pred_parts": under,
            "parts_per_gt_part": pred_parts / gt_parts if gt_parts else None,
            "foreground_iou": float(np.mean(fg_ious)) if fg_ious else None, "failed_views": failed,
            "material_purity": pure / with_material if with_material else None,
            "aggregation": "mean over ground-truth parts of all views; foreground IoU: mean over views "
                           "(failed views 0); parts per gt part: all predicted over all ground-truth parts; "
                           "material purity: share of ground-truth object pixels whose predicted part's "
                           "majority ground-truth material is their own (what a labeller that is always "
                           "right could reach with these parts)"}


def _material_purity(gt: np.ndarray, pred: np.ndarray, record: dict) -> tuple[int, int]:
    """(pixels whose predicted part's majority material is their own, pixels with a
    ground-truth material) of one view; parts of one material merged cost nothing here,
    parts of two materials merged cost the smaller one's pixels."""
    materials = {int(k): v["material"] for k, v in (record["gt"].get("parts") or {}).items() if "material" in v}
    if not materials:
        return 0, 0
    names = sorted(set(materials.values()))
    code = np.zeros(int(gt.max()) + 1, np.int64)
    for part, name in materials.items():
        if part < len(code):
            code[part] = names.index(name) + 1
    truth = code[gt]
    majority = np.zeros(int(pred.max()) + 1, np.int64)
    for part, name in majority_gt_material(gt, pred, materials).items():
        majority[part] = names.index(name) + 1
    has = truth > 0
    return int((has & (majority[pred] == truth)).sum()), int(has.sum())


def _vote_materials(ws: Workspace, object_id: str) -> dict[tuple[str, int], str]:
    """(view, part) -> material of the refine stage's vote before any composite correction
    (records without `vote_labels` predate it: their labels when no correction was made)."""
    record = ws.read_record("refine", object_id) or {}
    labels = record.get("vote_labels")
    if labels is None:
        if (record.get("composite") or {}).get("corrections"):
            return {}
        labels = record.get("labels", [])
    return {(l["view"], int(l["part"])): l["material"] for l in labels if l.get("material")}


def score_materials(ws: Workspace) -> dict[str, Any] | None:
    """Part-material accuracy of raw (accepted query answers), vote (the cross-view vote
    alone: the headline, it needs no oracle) and refined labels (after the composite; with
    the mock backend its corrections come from ground truth, which the section says)."""
    stats = {s: collections.Counter() for s in ("raw", "vote", "refined")}
    mock_composite = False
    for object_id, record, view, gt in _gt_views(ws):
        gt_material = {int(k): v["material"] for k, v in record["gt"]["parts"].items()}
        try:
            _, pred = view_part_map(ws, object_id, view, "raw")
        except ItemError:
            continue
        truth = majority_gt_material(gt, pred, gt_material)
        for source, stage in (("raw", "query"), ("vote", "refine"), ("refined", "refine")):
            if not ws.has_record(stage, object_id):
                continue
            if source == "vote":
                labels = _vote_materials(ws, object_id)
            else:
                labels = {k: v.material for k, v in part_labels(ws, object_id, source).items()}
            if source == "refined":
                rec = ws.read_record("refine", object_id) or {}
                mock_composite |= bool(rec.get("mock")) and (rec.get("composite") or {}).get("status") == "ok"
            for pid, material in truth.items():
                stats[source]["parts"] += 1
                label = labels.get((view["name"], pid))
                if label is None:
                    continue
                stats[source]["labelled"] += 1
                stats[source]["correct"] += label == material
    out: dict[str, Any] = {}
    for source, c in stats.items():
        if c["parts"]:
            out[source] = {"accuracy": c["correct"] / c["labelled"] if c["labelled"] else None,
                           "accuracy_over_all_parts": c["correct"] / c["parts"],
                           "coverage": c["labelled"] / c["parts"], "parts": c["parts"]}
    if "vote" in out:
        out["headline"] = "vote: cross-view vote alone (no composite correction, no oracle)"
    if "refined" in out and mock_composite:
        out["refined"]["composite"] = "mock: corrections read from ground truth (an oracle, not a model)"
    return out or None


def score_maps(ws: Workspace) -> dict[str, Any] | None:
    """Errors of the rasterized shard maps against maps painted from the ground truth."""
    files = shard_files(ws.root / "shards" / "data")
    if not files:
        return None
    # Paint the truth as the shards were painted (reports before --youngs existed: "table").
    config = (ws.read_report("rasterize") or {}).get("config") or {}
    physics = PhysicsCache(ws.materials, config.get("youngs", "table" if config else "report"))
    acc = {name: MetricAccumulator() for name in ("friction", "shore", "youngs_modulus", "density")}
    cache: dict[str, Any] = {}
    gt_pixels = covered = 0
    for row in iter_rows(files):
        object_id = row["object_id"]
        if object_id not in cache:
            record = ws.object_record(object_id)
            cache.clear()
            cache[object_id] = (record, part_labels(ws, object_id, "gt") if record.get("gt") else None)
        record, gt_labels = cache[object_id]
        if gt_labels is None:
            continue
        view = next((v for v in record["views"] if v["name"] == row["view"]), None)
        if view is None or not view.get("gt_parts"):
            continue
        fg, parts = view_part_map(ws, object_id, view, "gt")
        index, palette, _ = paint_view(fg, parts, {p: l for (v, p), l in gt_labels.items() if v == view["name"]}, physics)
        pred = decode_row(row, with_image=False)
        truth_valid = index > 0
        both = truth_valid & pred["valid"]
        gt_pixels += int(truth_valid.sum())
        covered += int(both.sum())
        for name, a in acc.items():
            values = np.asarray([np.nan if e.values is None else e.values[name] for e in palette], np.float64)
            a.add(pred[name][both], values[index][both])
    if not gt_pixels:
        return None
    return {"properties": {k: a.result() for k, a in acc.items()},
            "coverage": covered / gt_pixels, "gt_pixels": gt_pixels,
            "aggregation": "plain mean over ground-truth foreground pixels that carry a label; shore on the 0-200 axis"}


def score_correspondence(ws: Workspace) -> dict[str, Any] | None:
    """Tracks against ground-truth part ids: pairwise precision and recall over (view, part)
    members, each member's true id being the ground-truth part covering most of it. Also
    the material-level precision: the share of cross-view pairs in one track whose members'
    materials agree, a member's material being the ground-truth material covering most of
    its pixels (as in score_materials); pairs pooled over all objects. A track that joins two
    parts of one finish (a bookcase's back and its shelves) costs part-level precision, not
    this and not the vote."""
    tp = fp = fn = 0
    joined = joined_same_material = 0
    objects = 0
    for object_id in ws.object_ids():
        record, refine = ws.object_record(object_id), ws.read_record("refine", object_id)
        if not refine or not record.get("gt"):
            continue
        gt_material = {int(k): v["material"] for k, v in (record["gt"].get("parts") or {}).items()}
        truth: dict[tuple[str, int], int] = {}
        material: dict[tuple[str, int], str] = {}
        for view in record["views"]:
            if not view.get("gt_parts"):
                continue
            try:
                _, pred = view_part_map(ws, object_id, view, "raw")
            except ItemError:
                continue
            gt = read_label_png(ws.object_file(object_id, view["gt_parts"]))
            ids = {int(g): str(int(g)) for g in np.unique(gt) if g > 0}
            for p, g in majority_gt_material(gt, pred, ids).items():
                truth[(view["name"], p)] = int(g)
            for p, m in majority_gt_material(gt, pred, gt_material).items():
                material[(view["name"], p)] = m
        track = {(m[0], int(m[1])): t["track"] for t in refine.get("tracks", []) for m in t["members"]}
        members = [m for m in track if m in truth]
        objects += 1
        for i, a in enumerate(members):
            for b in members[i + 1:]:
                if a[0] == b[0]:
                    continue  # pairs within one view are never in one track by construction
                same_track, same_part = track[a] == track[b], truth[a] == truth[b]
                tp += same_track and same_part
                fp += same_track and not same_part
                fn += same_part and not same_track
                if same_track and a in material and b in material:
                    joined += 1
                    joined_same_material += material[a] == material[b]
    if not objects:
        return None
    return {"objects": objects, "pair_precision": tp / (tp + fp) if tp + fp else None,
            "pair_recall": tp / (tp + fn) if tp + fn else None,
            "material_pair_precision": joined_same_material / joined if joined else None,
            "aggregation": "pairs of (view, part) across views, all objects pooled"}


SCORERS: list[tuple[str, Callable[[Workspace], dict[str, Any] | None]]] = [
    ("segmentation", score_segmentation),
    ("materials", score_materials),
    ("correspondence", score_correspondence),
    ("maps", score_maps),
]


def score(ws: Workspace) -> dict[str, Any]:
    if not any(ws.object_record(o).get("gt") for o in ws.object_ids()):
        raise UserError(f"{ws.root}: no object carries ground truth; nothing to score")
    return {name: fn(ws) for name, fn in SCORERS}
