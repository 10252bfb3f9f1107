"""ABO abo-benchmark-material renders, with mass from abo-listings (docs/layouts.md, `abo`)."""
from __future__ import annotations

import csv
import gzip
import io
import json
import logging
import re
import zlib
from pathlib import Path

from physlabel.errors import ItemError, UserError
from physlabel.fsutil import inside, open_inside, read_inside, safe_join
from physlabel.ingest.common import SourceObject, SourceView, flip_yz_axes, present, read_json_inside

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


def read_listing_masses(listings_dir: Path, root: Path | None = None) -> dict[str, float]:
    """item_id -> kg from every listings_*.json.gz (gzip JSON Lines) in the folder, each of
    which must lie inside `root` (default: the folder). Lines that are not JSON records are
    skipped and counted (one warning per file); a file that cannot be opened or decompressed
    stops the ingest (UserError naming it)."""
    masses: dict[str, float] = {}
    for path in sorted(Path(listings_dir).glob("listings_*.json.gz")):
        skipped = 0
        try:
            with open_inside(root or listings_dir, path) as raw, gzip.GzipFile(fileobj=raw) as f:
                for line in f:
                    try:
                        rec = json.loads(line.decode("utf-8"))
                    except (UnicodeDecodeError, ValueError):
                        rec = None
                    if not isinstance(rec, dict):
                        skipped += 1
                        continue
                    kg = weight_to_kg(rec.get("item_weight"))
                    if kg is not None and isinstance(rec.get("item_id"), str):
                        masses.setdefault(rec["item_id"], kg)
        except (ItemError, OSError, EOFError, zlib.error) as exc:
            raise UserError(f"listings file {path} cannot be read or decompressed ({exc}); "
                            "download it again, or move it away to ingest without its masses") from None
        if skipped:
            log.warning("%s: %d unreadable line%s skipped", path, skipped, "" if skipped == 1 else "s")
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

    def preload(self) -> None:
        """Read the files every object shares, so a bad one stops the ingest before any object."""
        self.masses()
        self.splits()

    def masses(self) -> dict[str, float]:
        if self._masses is None:
            # the default folder is part of the source and must stay inside it; --listings is the user's choice
            root = self.src if self.listings == self.src / "listings" / "metadata" else self.listings
            self._masses = read_listing_masses(self.listings, root) if self.listings.is_dir() else {}
        return self._masses

    def splits(self) -> dict[str, str]:
        if self._splits is None:
            self._splits = {}
            path = self.src / "train_test_split.csv"
            if present(path):
                try:
                    rows = list(csv.reader(io.StringIO(read_inside(self.src, path).decode("utf-8"), newline="")))
                except (ItemError, UnicodeDecodeError, csv.Error) as exc:
                    raise UserError(f"{path} is unreadable ({exc}); fix or remove it and rerun") from None
                for row in rows:
                    if len(row) >= 2 and row[1].strip().upper() in ("TRAIN", "TEST"):
                        self._splits[row[0].strip()] = row[1].strip().lower()
        return self._splits

    def load_object(self, object_id: str) -> SourceObject:
        root = safe_join(self.src, object_id)
        meta = read_json_inside(root, root / "metadata.json", "metadata.json")
        cams = meta.get("views")
        if not isinstance(cams, list):
            raise ItemError("metadata.json has no list of views")
        views, errors = [], []
        render_root = inside(root, root / "render")
        for scene_dir in sorted(p for p in render_root.iterdir() if p.is_dir()):
            scene = scene_dir.name
            inside(root, scene_dir)  # listing a folder outside would read outside the source
            for image in sorted(scene_dir.glob("render_*.jpg"), key=_view_order):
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
                            split=self.splits().get(object_id), view_errors=errors, source=f"abo:{object_id}",
                            root=root)


def _index(stem: str) -> int | None:
    m = re.search(r"_(\d+)$", stem)
    return int(m.group(1)) if m else None


def _view_order(image: Path) -> tuple[bool, int, str]:
    v = _index(image.stem)  # names without an index sort last (and fail as views)
    return v is None, v or 0, image.name


def _first(root: Path, scene: str, kind: str, filename: str) -> Path | None:
    # Per-scene folders (kind/<scene>/file) when present, else kind/file.
    for candidate in (root / kind / scene / filename, root / kind / filename):
        if present(candidate):
            return candidate
    return None
