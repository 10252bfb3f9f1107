"""ABO abo-benchmark-material renders, with mass from abo-listings (docs/layouts.md, `abo`)."""
from __future__ import annotations

import csv
import gzip
import json
import logging
import re
from pathlib import Path

from physlabel.errors import ItemError
from physlabel.fsutil import safe_join
from physlabel.ingest.common import SourceObject, SourceView, flip_yz_axes

log = logging.getLogger(__name__)

# item_weight units seen in abo-listings, to kilograms.
UNIT_TO_KG = {"pounds": 0.45359237, "pound": 0.45359237, "lbs": 0.45359237, "ounces": 0.028349523125,
              "ounce": 0.028349523125, "grams": 0.001, "gram": 0.001, "kilograms": 1.0, "kilogram": 1.0}
# ABO renders treat depth >= 65000 as background.
ABO_DEPTH_BACKGROUND = 65000.0


def weight_to_kg(item_weight) -> float | None:
    """kg from an abo-listings `item_weight` list; None when absent or in an unknown unit."""
    if not isinstance(item_weight, list):
        return None
    for entry in item_weight:
        if not isinstance(entry, dict):
            continue
        for candidate in (entry.get("normalized_value"), entry):
            if isinstance(candidate, dict) and "value" in candidate:
                factor = UNIT_TO_KG.get(str(candidate.get("unit", "")).lower())
                try:
                    value = float(candidate["value"])
                except (TypeError, ValueError):
                    continue
                if factor is not None and value > 0:
                    return value * factor
    return None


def read_listing_masses(listings_dir: Path) -> dict[str, float]:
    """item_id -> kg from every listings_*.json.gz (gzip JSON Lines) in the folder."""
    masses: dict[str, float] = {}
    for path in sorted(Path(listings_dir).glob("listings_*.json.gz")):
        with gzip.open(path, "rt", encoding="utf-8") as f:
            for line_no, line in enumerate(f, 1):
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    log.warning("%s:%d is not JSON; skipped", path.name, line_no)
                    continue
                kg = weight_to_kg(rec.get("item_weight"))
                if kg is not None and rec.get("item_id"):
                    masses.setdefault(rec["item_id"], kg)
    return masses


class AboLayout:
    name = "abo"

    def __init__(self, src: Path, listings: Path | None = None):
        self.src = Path(src)
        self.listings = Path(listings) if listings else self.src / "listings" / "metadata"
        self._masses: dict[str, float] | None = None
        self._splits: dict[str, str] | None = None

    @staticmethod
    def detect(src: Path) -> bool:
        return any((p / "metadata.json").is_file() and (p / "render").is_dir() for p in Path(src).iterdir() if p.is_dir())

    def list_objects(self) -> list[str]:
        return sorted(p.name for p in self.src.iterdir() if (p / "metadata.json").is_file())

    def masses(self) -> dict[str, float]:
        if self._masses is None:
            self._masses = read_listing_masses(self.listings) if self.listings.is_dir() else {}
        return self._masses

    def splits(self) -> dict[str, str]:
        if self._splits is None:
            self._splits = {}
            path = self.src / "train_test_split.csv"
            if path.is_file():
                with open(path, newline="") as f:
                    for row in csv.reader(f):
                        if len(row) >= 2 and row[1].strip().upper() in ("TRAIN", "TEST"):
                            self._splits[row[0].strip()] = row[1].strip().lower()
        return self._splits

    def load_object(self, object_id: str) -> SourceObject:
        root = safe_join(self.src, object_id)
        try:
            meta = json.loads((root / "metadata.json").read_text())
            cams = meta["views"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ItemError(f"metadata.json is unreadable or has no views ({exc})") from None
        views, errors = [], []
        render_root = root / "render"
        for scene_dir in sorted(p for p in render_root.iterdir() if p.is_dir()):
            scene = scene_dir.name
            for image in sorted(scene_dir.glob("render_*.jpg"), key=lambda p: _index(p.stem)):
                v = _index(image.stem)
                name = f"{scene}_{v}"
                if v is None or v >= len(cams) or not isinstance(cams[v], dict):
                    errors.append({"view": name, "reason": f"inconsistent cameras: metadata.json has no camera for view {v}"})
                    continue
                cam = cams[v]
                try:
                    K, pose = cam["K"], flip_yz_axes(cam["pose"])
                except (KeyError, ValueError, TypeError):
                    errors.append({"view": name, "reason": f"inconsistent cameras: view {v} lacks a valid K or pose"})
                    continue
                views.append(SourceView(
                    name=name, image=image, K=K, c2w=pose,
                    mask=_first(root, scene, "segmentation", f"segmentation_{v}.jpg"), mask_threshold=127,
                    depth=_first(root, scene, "depth", f"depth_{v}.exr"), depth_invalid_above=ABO_DEPTH_BACKGROUND,
                ))
        return SourceObject(object_id=object_id, views=views, mass_kg=self.masses().get(object_id),
                            split=self.splits().get(object_id), view_errors=errors, source=f"abo:{object_id}")


def _index(stem: str) -> int | None:
    m = re.search(r"_(\d+)$", stem)
    return int(m.group(1)) if m else None


def _first(root: Path, scene: str, kind: str, filename: str) -> Path | None:
    # Per-scene folders (kind/<scene>/file) when present, else kind/file.
    for candidate in (root / kind / scene / filename, root / kind / filename):
        if candidate.is_file():
            return candidate
    return None
