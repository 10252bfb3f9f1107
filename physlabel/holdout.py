"""The ABO-500 test objects (the NeRF2Physics split the report's mass table is measured on),
held out of every training and validation split.

Objects are matched by ABO item id: an object id is an ABO item id (`abo` layout) or an
ABO-500 scene name `<item_id>_<suffix>` (`abo500` layout); `item_id()` is the part before
the first '_', as the NeRF2Physics evaluation code looks ground truth up. The list of test
items comes from an ABO-500 copy's `splits.json` (`test` list); it is stored in the
workspace (`workspace.json` -> `holdout`) and in every shard's Parquet metadata, so that
`train` can refuse shards whose train or validation rows hold one of them.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterable

from physlabel.errors import UserError
from physlabel.shards import open_shard

NAME = "ABO-500 test"
METADATA_KEY = "physlabel_holdout"  # shard schema metadata: {"name": NAME, "items": [...]}


def item_id(object_id: str) -> str:
    return str(object_id).split("_")[0]


def read_abo500_test_items(path: str | Path) -> list[str]:
    """Item ids of the `test` list of an ABO-500 `splits.json` (PATH is the file or its folder)."""
    from physlabel.ingest.abo500 import Abo500Layout

    p = Path(path)
    root = p.parent if p.name == "splits.json" else p
    if not (root / "splits.json").is_file():
        raise UserError(f"hold-out {path}: no ABO-500 splits.json there (give the ABO-500 folder or its splits.json)")
    try:
        splits = Abo500Layout(root).splits()
    except (ValueError, AttributeError, TypeError) as exc:  # malformed JSON or shape
        raise UserError(f"hold-out {root / 'splits.json'}: not an ABO-500 split file ({exc})") from None
    items = sorted({item_id(scene) for scene, split in splits.items() if split == "test"})
    if not items:
        raise UserError(f"hold-out {root / 'splits.json'}: its test list is empty")
    return items


def workspace_holdout(info: dict[str, Any]) -> dict[str, Any] | None:
    """The hold-out a workspace stores, or None."""
    held = info.get("holdout")
    return held if isinstance(held, dict) and held.get("items") else None


def merge(old: dict[str, Any] | None, items: Iterable[str], source: str) -> dict[str, Any]:
    """Hold-out lists only grow: an item once held out stays held out."""
    sources = list((old or {}).get("sources") or [])
    if source not in sources:
        sources.append(source)
    return {"name": NAME, "items": sorted(set((old or {}).get("items") or []) | set(items)), "sources": sources}


def shard_metadata(held: dict[str, Any] | None) -> dict[str, str]:
    """Extra Parquet metadata for a shard (empty without a hold-out)."""
    if not held:
        return {}
    return {METADATA_KEY: json.dumps({"name": NAME, "items": sorted(held["items"])})}


def items_in_shards(files: Iterable[Path]) -> set[str]:
    """Union of the hold-out lists the shards carry."""
    items: set[str] = set()
    for path in files:
        raw = (open_shard(path).schema_arrow.metadata or {}).get(METADATA_KEY.encode())
        if raw:
            items.update(json.loads(raw.decode()).get("items") or [])
    return items


def held_out_rows(files: Iterable[Path], items: set[str]) -> dict[str, list[str]]:
    """{file name: sorted object ids of held-out items in it} (object_id column only)."""
    found: dict[str, list[str]] = {}
    for path in files:
        ids = {o for batch in open_shard(path).iter_batches(columns=["object_id"]) for o in batch.column(0).to_pylist()}
        hits = sorted(o for o in ids if item_id(o) in items)
        if hits:
            found[Path(path).name] = hits
    return found


def refuse_test_objects(files: list[Path], extra_items: Iterable[str] = ()) -> None:
    """UserError when train/validation shards hold an ABO-500 test object (see module doc)."""
    items = items_in_shards(files) | set(extra_items)
    if not items:
        return
    found = held_out_rows(files, items)
    if found:
        objects = sorted({o for hits in found.values() for o in hits})
        raise UserError(
            f"{len(objects)} {NAME} object(s) are in the training/validation shards ({', '.join(objects[:3])}"
            f"{' ...' if len(objects) > 3 else ''} in {', '.join(sorted(found)[:2])}): they are the report's test set. "
            "Re-ingest with the hold-out (`physlabel ingest SRC WS --holdout ABO500`) and rasterize again, "
            "or pass --allow-test-objects")


def for_ingest(reader: Any, path: str | Path | None, ws_root: Path) -> dict[str, Any] | None:
    """The hold-out an ingest stores: the workspace's earlier one, plus `--holdout PATH`, plus
    the test list of an ABO-500 source itself."""
    info_path = Path(ws_root) / "workspace.json"
    held = None
    if info_path.is_file():
        try:
            held = workspace_holdout(json.loads(info_path.read_text()))
        except (ValueError, OSError):
            held = None  # a corrupt workspace.json is reported by Workspace.open
    if path is not None:
        held = merge(held, read_abo500_test_items(path), str(Path(path).resolve()))
    if getattr(reader, "name", "") == "abo500":
        items = [item_id(s) for s, split in reader.splits().items() if split == "test"]
        if items:
            held = merge(held, items, str((Path(reader.src) / "splits.json").resolve()))
    return held


def split_of(ws: Any, object_id: str, split: str, split_from: str) -> dict[str, str]:
    """The record's split: "test" for a held-out item, whatever the source or hash said."""
    held = workspace_holdout(ws.info)
    if held and split != "test" and item_id(object_id) in set(held["items"]):
        return {"split": "test", "split_from": "holdout", "split_before_holdout": split}
    return {"split": split, "split_from": split_from}


def apply_to_records(ws: Any) -> list[str]:
    """Move objects ingested before the hold-out was known into the test split; returns them.
    (Their later stages see a changed ingest record and rerun.)"""
    held = workspace_holdout(ws.info)
    if not held:
        return []
    items, moved = set(held["items"]), []
    for object_id in ws.object_ids():
        if item_id(object_id) not in items:
            continue
        record = ws.object_record(object_id)
        if record.get("split") != "test":
            record.update(split_of(ws, object_id, record.get("split"), record.get("split_from", "source")))
            ws.write_record("ingest", object_id, record)
            moved.append(object_id)
    return moved
