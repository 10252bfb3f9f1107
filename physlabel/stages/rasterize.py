"""Rasterize: per-part labels -> physical values -> palette-encoded maps in Parquet shards.

The shard plan is fixed before any work (objects sorted by id, grouped by split, at most
`shard_size` rows a file, an object never split across files unless it alone is larger),
so file names and contents do not depend on workers or on where a previous run stopped.
Each shard carries a fingerprint of its inputs; a rerun rewrites only missing or stale
shards, and those written without an object of their plan (it failed) once that object,
tried again first, now succeeds.
Memory is bounded by one row group of rows.
"""
from __future__ import annotations

import collections
import hashlib
import json
import contextlib
import logging
import re
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np
import pyarrow.parquet as pq
from tqdm import tqdm

from physlabel import __version__
from physlabel.errors import ItemError, UserError
from physlabel.fsutil import atomic_write_json
from physlabel.imageio import ids_in, is_plain_8bit_png
from physlabel.labels import (LABEL_SOURCES, PartLabel, StoredPartMap, part_labels, read_part_map, resolve_source,
                              upstream_stages, usable_label_count)
from physlabel.holdout import shard_metadata, workspace_holdout
from physlabel.material_table import MaterialTable
from physlabel.physics import YOUNGS_MODES, part_physics
from physlabel.review.corrections import corrections_state
from physlabel.shards import PROPERTIES, SPLITS, PaletteEntry, make_row, shard_files, shard_name, write_dataset_card, write_shard
from physlabel.stages.executors import map_ordered, usable_cpus
from physlabel.stages.report import FAILED, ITEM, SKIPPED, WAITING, Outcome, StageReport
from physlabel.stages.runner import run_item
from physlabel.workspace import Workspace

log = logging.getLogger(__name__)
FINGERPRINT_KEY = "physlabel_fingerprint"
NO_USABLE_LABEL = "no usable label"
_LICENSE_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9.+-]{0,63}$")  # an SPDX id or a Hub license name


@dataclass(frozen=True)
class RasterizeConfig:
    labels: str = "auto"  # auto | refined | raw | gt
    shard_size: int = 1000  # rows (views) per file
    row_group_size: int = 128
    youngs: str = "report"  # report: Shore -> E clipped, every material; table: the table's e_from (docs/physics.md)
    color_column: bool = False  # label_color: the labels in material colours (costs a PNG encode per view)
    license: str | None = None  # the dataset card's license (cannot change a shard, so not in its fingerprint)

    def __post_init__(self):
        if self.license is not None and not _LICENSE_RE.match(self.license):
            raise UserError(f"--license {self.license!r} is not a license id (e.g. cc-by-4.0, apache-2.0, other)")
        if self.labels not in LABEL_SOURCES:
            raise UserError(f"--labels must be one of {', '.join(LABEL_SOURCES)}")
        if self.youngs not in YOUNGS_MODES:
            raise UserError(f"--youngs must be one of {', '.join(YOUNGS_MODES)}")
        if self.shard_size < 1 or self.row_group_size < 1:
            raise UserError("--shard-size and --row-group-size must be at least 1")


class PhysicsCache:
    """part_physics per (material, reading, scale): parts repeat across views and objects."""

    def __init__(self, table: MaterialTable, youngs: str = "report"):
        self.table, self.youngs = table, youngs
        self._cache: dict[tuple, PaletteEntry] = {}

    def entry(self, label: PartLabel, part_id: int) -> PaletteEntry:
        key = (label.material, label.shore, label.shore_scale, label.source)
        base = self._cache.get(key)
        if base is None:
            material = self.table[label.material]
            phys = part_physics(material, label.shore, label.shore_scale, youngs=self.youngs)
            base = PaletteEntry(material_id=phys.material_id, material=phys.material, label_source=label.source,
                                shore_scale=phys.shore_scale, values={k: getattr(phys, k) for k in PROPERTIES})
            self._cache[key] = base
        return PaletteEntry(part_id=part_id, material_id=base.material_id, material=base.material,
                            label_source=base.label_source, shore_scale=base.shore_scale, values=base.values)


def paint_view(fg: np.ndarray, parts: np.ndarray, labels: dict[int, PartLabel],
               physics: PhysicsCache) -> tuple[np.ndarray, list[PaletteEntry], bool]:
    """Palette index map and palette for one view, and whether the index map is the part
    map itself (parts 1..k all in the foreground, none outside it, no foreground pixel
    without a part: the common case, whose index map needs no painting or encoding).
    Unlabelled parts get NaN entries."""
    top = int(parts.max(initial=0))
    small = parts.dtype == np.uint8 or parts.min(initial=0) >= 0 and top < 256
    parts_u8 = parts.astype(np.uint8, copy=False) if small else None
    fg_u8 = fg.view(np.uint8) if fg.dtype == bool else (fg > 0).view(np.uint8)
    # the ids in the foreground; 0 among them: foreground pixels in no part (orphans)
    ids = ids_in(parts_u8 if small else np.clip(parts, 0, None), fg_u8)
    orphans = bool(ids) and ids[0] == 0
    palette = [PaletteEntry()]  # 0 = background
    lut = np.zeros(256 if small else top + 1, dtype=np.int32)
    for pid in ids[1:] if orphans else ids:
        label = labels.get(pid)
        if label is not None and label.material in physics.table.by_name:
            palette.append(physics.entry(label, pid))
        else:
            palette.append(PaletteEntry(part_id=pid))
        lut[pid] = len(palette) - 1
    if orphans:  # foreground the segmentation left without a part: invalid, not background
        palette.append(PaletteEntry())
    if small and len(palette) <= 256:  # the common case: OpenCV passes over uint8 maps
        # part 0 and everything outside the foreground look up index 0
        masked = cv2.bitwise_and(parts_u8, parts_u8, mask=fg_u8)
        if not orphans and ids == list(range(1, len(ids) + 1)) and cv2.countNonZero(masked) == cv2.countNonZero(parts_u8):
            return parts_u8, palette, True  # entry i is part i: the index map is the part map
        index = cv2.LUT(masked, lut.astype(np.uint8))
        if orphans:
            index[(parts_u8 == 0) & (fg_u8 > 0)] = len(palette) - 1
        return index, palette, False
    index = lut[np.clip(parts, 0, None)]
    if orphans:
        index[fg & (parts <= 0)] = len(palette) - 1
    index[fg_u8 == 0] = 0
    return index, palette, False


@dataclass
class RasterizeReport(StageReport):
    """A stage report that also counts, by reason, the views left out of the objects written
    this run: a view upstream made no part map for is no failure, but the report says why a
    shard has fewer rows than its objects have views."""

    views_left_out: collections.Counter = field(default_factory=collections.Counter)

    def summary(self) -> str:
        text = super().summary()
        if self.views_left_out:
            top = "; ".join(f"{n}x {r}" for r, n in self.views_left_out.most_common(3))
            n = sum(self.views_left_out.values())
            text += f"\n  {n} view{'s' if n != 1 else ''} left out (no part map upstream): {top}"
        return text

    def as_dict(self) -> dict[str, Any]:
        return {**super().as_dict(), "views_left_out": {"count": sum(self.views_left_out.values()),
                                                         "reasons": dict(self.views_left_out.most_common(20))}}


def _upstream_left_out(view: dict[str, Any], segment_views: dict[str, Any], source: str) -> str | None:
    """Why upstream made no part map for the view (segment failed on it, no ground-truth
    map), or None: it made one, so the view belongs in the shard."""
    if source == "gt":
        return None if view.get("gt_parts") else "no ground-truth part map"
    entry = segment_views.get(view["name"])
    if not entry:
        return "not segmented"
    return None if entry.get("status") == "ok" else f"segment failed: {entry.get('reason', 'no reason given')}"


def _stored_part_map(ws: Workspace, object_id: str, view: dict[str, Any], source: str) -> StoredPartMap:
    """read_part_map for a view upstream made a part map for: a missing or unreadable file
    fails the object with the view's name, rather than the view vanishing from the shard."""
    try:
        return read_part_map(ws, object_id, view, source)
    except ItemError as exc:
        reason, name = str(exc), view["name"]
        raise ItemError(reason if reason.startswith(f"view {name}") else f"view {name}: {reason}") from None


def _object_rows(ws: Workspace, object_id: str, source: str, physics: PhysicsCache,
                 color: bool = False) -> tuple[list[dict[str, Any]], list[str]]:
    """The object's rows, and why each view left out of them has no part map upstream."""
    record = ws.object_record(object_id)
    labels = part_labels(ws, object_id, source, human=True)  # a person's corrections win
    segment_views = {} if source == "gt" else (ws.read_record("segment", object_id) or {}).get("views", {})
    rows, left_out = [], []
    for view in record["views"]:
        if (why := _upstream_left_out(view, segment_views, source)) is not None:
            left_out.append(why)  # known upstream (status shows segment's); the others go on
            continue
        stored = _stored_part_map(ws, object_id, view, source)
        view_labels = {pid: lab for (v, pid), lab in labels.items() if v == view["name"]}
        index, palette, is_part_map = paint_view(stored.fg, stored.parts, view_labels, physics)
        # the stored uint8 map's PNG is the index PNG when the two maps are one (about a
        # fifth of a view's cost saved); write_label_png writes it otherwise
        reuse = is_part_map and is_plain_8bit_png(stored.png)
        image_path = ws.object_file(object_id, view["image"])
        rows.append(make_row(
            object_id=object_id, view=view["name"], split=record["split"], image_bytes=image_path.read_bytes(),
            image_name=f"{object_id}/{image_path.name}", index=index, palette=palette,
            K=view.get("K"), c2w=view.get("c2w"), mass_kg=record.get("mass_kg"), color=color,
            index_png=stored.png if reuse else None))
    if not rows:
        raise ItemError(f"no view can be rasterized ({left_out[0] if left_out else 'no views'})")
    return rows, left_out


def _object_fingerprint(ws: Workspace, object_id: str, source: str) -> str:
    parts = [object_id, source] + [f"{s}:{ws.record_fingerprint(s, object_id)}" for s in upstream_stages(source)]
    if source != "gt" and (human := corrections_state(ws, object_id)) is not None:  # only when there are any,
        parts.append(f"review:{human}")  # so older shards stay current
    return "|".join(parts)


def plan_shards(ws: Workspace, config: RasterizeConfig) -> tuple[dict[str, Any], dict[str, str]]:
    """The shard plan and the objects left out with their reason."""
    table_hash = hashlib.sha1((ws.root / "materials.toml").read_bytes()).hexdigest()[:12]
    holdout_meta = shard_metadata(workspace_holdout(ws.info))  # written into every shard (physlabel.holdout)
    by_split: dict[str, list[tuple[str, int, str]]] = {s: [] for s in SPLITS}
    excluded: dict[str, str] = {}
    for object_id in ws.object_ids():
        try:
            source = resolve_source(ws, object_id, config.labels)
            missing = [s for s in upstream_stages(source) if not ws.has_record(s, object_id)]
            if missing:
                raise ItemError(f"no {missing[0]} record yet")
            last = upstream_stages(source)[-1]
            if (changed := ws.stale_link(last, object_id)) is not None:
                raise ItemError(f"{last} is stale ({changed} changed since); rerun the stages after {changed}")
            if not usable_label_count(ws, object_id, source):
                raise ItemError(f"{NO_USABLE_LABEL} ({source}: no part has an accepted answer)")
            record = ws.object_record(object_id)
            if record.get("split") not in by_split:
                raise ItemError(f"object.json's split {record.get('split')!r} is not one of {', '.join(SPLITS)}")
        except ItemError as exc:
            excluded[object_id] = str(exc)
            continue
        by_split[record["split"]].append((object_id, len(record["views"]), _object_fingerprint(ws, object_id, source)))
    shards = []
    for split in SPLITS:
        groups: list[list[tuple[str, int, str]]] = []
        for obj in by_split[split]:
            if groups and sum(n for _, n, _ in groups[-1]) + obj[1] <= config.shard_size:
                groups[-1].append(obj)
            else:
                groups.append([obj])
        for i, group in enumerate(groups):
            fp = hashlib.sha1(json.dumps([__version__, table_hash, config.labels, config.youngs, holdout_meta,
                                          [g[2] for g in group]] + (["color"] if config.color_column else [])
                                         ).encode()).hexdigest()
            shards.append({"file": shard_name(split, i, len(groups)), "split": split,
                           "objects": [g[0] for g in group], "rows": sum(g[1] for g in group), "fingerprint": fp})
    return {"labels": config.labels, "shard_size": config.shard_size, "shards": shards}, excluded


def _shard_fingerprint(path: Path) -> str | None:
    """The fingerprint of the inputs the shard was written from; None: no shard there."""
    if not path.is_file():
        return None
    try:
        meta = pq.read_schema(path).metadata or {}
    except Exception:  # a foreign or damaged file is rewritten
        return None
    return meta.get(FINGERPRINT_KEY.encode(), b"").decode()


def _shard_object_ids(path: Path) -> set[str] | None:
    """The objects the shard holds (one small column read): its plan's objects that failed
    when it was written are not among them. None: a damaged file, nothing usable in it."""
    try:
        return set(pq.read_table(path, columns=["object_id"]).column("object_id").to_pylist())
    except Exception:
        return None


def _objects_held_current(path: Path, shard: dict[str, Any]) -> set[str] | None:
    """The objects of the plan the shard holds, when it was written from the current inputs;
    None: it must be written (missing, stale, damaged, or holding others)."""
    if _shard_fingerprint(path) != shard["fingerprint"]:
        return None
    present = _shard_object_ids(path)
    return present if present is not None and present <= set(shard["objects"]) else None


def default_threads() -> int:
    """The CPUs this process may use, at most 8 (past that the single Parquet writer limits)."""
    return min(8, usable_cpus())


def rasterize(ws: Workspace, config: RasterizeConfig = RasterizeConfig(), *, force: bool = False,
              progress: bool = True, threads: int | None = None) -> StageReport:
    """Write all shards of the plan that are missing or stale; returns counts per object.
    Objects blocked upstream wait; objects without a usable label fail with that reason.
    `threads` paint and encode objects at once (default: default_threads()); each shard
    is still one ordered writer, so its bytes do not depend on the count."""
    threads = default_threads() if threads is None else threads
    if threads < 1:
        raise UserError("--threads must be at least 1")
    # OpenCV's PNG encoder and file reads release the GIL, so threads use several cores;
    # one thread paints in this one
    threaded = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="rasterize") if threads > 1 else None
    with ws.lock(), threaded or contextlib.nullcontext():  # the lock also removes a killed run's temporary files
        return _rasterize(ws, config, force=force, progress=progress, pool=threaded, ahead=2 * threads)


def _rasterize(ws: Workspace, config: RasterizeConfig, *, force: bool, progress: bool,
               pool: ThreadPoolExecutor | None, ahead: int) -> StageReport:
    start = time.perf_counter()
    report = RasterizeReport(stage="rasterize")
    data_dir = ws.root / "shards" / "data"
    plan, excluded = plan_shards(ws, config)
    for object_id, reason in excluded.items():
        if reason.startswith(NO_USABLE_LABEL):
            ws.record_failure("rasterize", object_id, reason)
            report.add(Outcome(FAILED, reason, ITEM))
        else:
            report.add(Outcome(WAITING))
    atomic_write_json(ws.root / "shards" / "plan.json", plan)
    physics = PhysicsCache(ws.materials, config.youngs)
    counts = {s: {"objects": 0, "rows": 0, "files": 0} for s in SPLITS}
    bar = tqdm(total=sum(s["rows"] for s in plan["shards"]), desc="rasterize", unit="view",
               disable=not progress, dynamic_ncols=True)
    try:
        for shard in plan["shards"]:
            path = data_dir / shard["file"]
            present = None if force else _objects_held_current(path, shard)
            retried = {} if present is None else _retry_missing(ws, config, physics, shard, present)
            if present is not None and all(outcome.status == FAILED for outcome, _ in retried.values()):
                report.counts[SKIPPED] += len(present)
                for outcome, _ in retried.values():
                    report.add(outcome)
                held = [o for o in shard["objects"] if o in present]
                written = pq.ParquetFile(path).metadata.num_rows
                bar.update(shard["rows"])
            else:
                held = []  # the objects that make it into the shard (a failed one does not)
                rows = _shard_rows(ws, shard, config, physics, report, bar, pool, ahead, held, retried)
                written = write_shard(path, rows,
                                      row_group_size=config.row_group_size, color=config.color_column,
                                      extra_metadata={FINGERPRINT_KEY: shard["fingerprint"],
                                                      **shard_metadata(workspace_holdout(ws.info))})
            c = counts[shard["split"]]
            c["files"] += 1
            c["rows"] += written
            c["objects"] += len(held)
    finally:
        bar.close()
    keep = {s["file"] for s in plan["shards"]}
    for stale in shard_files(data_dir):
        if stale.name not in keep:  # from an earlier plan (other shard count or split)
            stale.unlink()
    write_dataset_card(ws.root / "shards", counts={s: c for s, c in counts.items() if c["files"]},
                       materials=[{"id": m.id, "name": m.name} for m in ws.materials],
                       source=ws.root.resolve().name, license=config.license, color=config.color_column,
                       labels=config.labels)  # the workspace's name: a published card holds no local path
    report.seconds = time.perf_counter() - start
    ws.write_report("rasterize", {**report.as_dict(), "config": vars(config), "version": __version__,
                                  "splits": counts, "excluded": excluded})
    return report


def _retry_missing(ws: Workspace, config: RasterizeConfig, physics: PhysicsCache, shard: dict[str, Any],
                   present: set[str]) -> dict[str, tuple[Outcome, Any]]:
    """The objects a current shard lacks failed when it was written: each gets another try,
    in plan order, up to the first that succeeds (then the shard is rewritten, and the
    others are painted with it on the pool; only that one's rows are held meanwhile). One
    that fails for good so costs its shard's other objects no rewrite every run."""
    retried = {}
    for object_id in (o for o in shard["objects"] if o not in present):
        retried[object_id] = _paint_object(ws, config, physics, object_id)
        if retried[object_id][0].status != FAILED:
            break
    return retried


def _paint_object(ws: Workspace, config: RasterizeConfig, physics: PhysicsCache, object_id: str) -> tuple[Outcome, Any]:
    """(outcome, (rows, views left out)) of one object; a failure is recorded."""
    return run_item(ws, "rasterize", object_id,
                    lambda: _object_rows(ws, object_id, resolve_source(ws, object_id, config.labels),
                                         physics, config.color_column))


def _shard_rows(ws: Workspace, shard: dict[str, Any], config: RasterizeConfig, physics: PhysicsCache,
                report: RasterizeReport, bar: tqdm, pool: ThreadPoolExecutor | None, ahead: int,
                held: list[str], painted: dict[str, tuple[Outcome, Any]]) -> Iterator[dict[str, Any]]:
    """The rows of the shard's objects in plan order; `held` gets the ids of those written;
    `painted`: objects already painted this run."""
    def object_rows(object_id: str) -> tuple[str, Outcome, Any]:
        done = painted.pop(object_id, None)  # popped: its rows are held no longer than needed
        return object_id, *(done or _paint_object(ws, config, physics, object_id))

    # Objects are painted ahead on the pool and their rows come back in plan order.
    for object_id, outcome, result in map_ordered(pool, object_rows, shard["objects"], ahead=ahead):
        report.add(outcome)
        if outcome.status != FAILED:  # a failed object is left out of the shard; the others go on
            rows, left_out = result
            report.views_left_out.update(left_out)
            held.append(object_id)
            bar.update(len(rows))
            yield from rows


def current_shard_objects(ws: Workspace, config: RasterizeConfig) -> tuple[set[str], set[str], dict[str, str]]:
    """(objects whose shard holds their current labels, objects in any shard written so
    far, objects the plan leaves out with the reason), for `physlabel status`. Both sets
    are what the files hold, not what their plan meant them to: an object that failed when
    its shard was written is in neither."""
    plan, excluded = plan_shards(ws, config)
    data_dir = ws.root / "shards" / "data"
    held = {path.name: _shard_object_ids(path) or set() for path in shard_files(data_dir)}
    current = {o for shard in plan["shards"] if _shard_fingerprint(data_dir / shard["file"]) == shard["fingerprint"]
               for o in held.get(shard["file"], set()) & set(shard["objects"])}
    written = set().union(*held.values())
    return current, written, excluded
