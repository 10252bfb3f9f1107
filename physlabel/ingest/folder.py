"""The generic layout: SRC/<object_id>/ of view images (docs/layouts.md, `folder`)."""
from __future__ import annotations

from pathlib import Path

from physlabel.errors import ItemError
from physlabel.fsutil import printable, safe_join
from physlabel.ingest.common import SourceObject, SourceView, present, read_json_inside

# WebP and BMP are stored as PNG; not TIFF: next to the views it is as often a depth or
# data map as a photo
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".webp", ".bmp")
DEPTH_EXTS = (".npy", ".png", ".exr")


def _first_existing(folder: Path, stem: str, exts: tuple[str, ...]) -> Path | None:
    for ext in exts:
        p = folder / f"{stem}{ext}"
        if present(p):
            return p
    return None


def _other_files_note(root: Path) -> str:
    """What the folder holds instead, so that a folder of, say, .heic photos says so."""
    kinds: dict[str, int] = {}
    for p in root.iterdir():
        if p.name.startswith(".") or p.name in ("cameras.json", "meta.json"):
            continue
        kind = "folder" if p.is_dir() else printable(p.suffix.lower()).encode("unicode_escape").decode() or "file"
        kinds[kind] = kinds.get(kind, 0) + 1
    if not kinds:
        return ""
    ranked = sorted(kinds.items(), key=lambda kv: (-kv[1], kv[0]))
    listed = ", ".join(f"{n} {kind}" for kind, n in ranked[:3])
    if len(ranked) > 3:
        listed += f" and {len(ranked) - 3} other kinds"
    return f" (it holds {listed}; views go directly in the object's folder, not in a subfolder of it)"


class FolderLayout:
    name = "folder"

    def __init__(self, src: Path):
        self.src = Path(src)

    def list_objects(self) -> list[str]:
        return sorted(p.name for p in self.src.iterdir() if p.is_dir() and not p.name.startswith("."))

    def load_object(self, object_id: str) -> SourceObject:
        root = safe_join(self.src, object_id)
        images: dict[str, Path] = {}
        errors: list[dict[str, str]] = []
        for p in sorted(root.iterdir()):
            if present(p) and p.suffix.lower() in IMAGE_EXTS:
                if p.stem in images:
                    errors.append({"view": printable(p.stem), "reason": f"two images for view {printable(p.stem)} "
                                   f"({printable(images[p.stem].name)}, {printable(p.name)}); kept the first"})
                    continue
                images[p.stem] = p
        cameras = {}
        if present(root / "cameras.json"):
            cams = read_json_inside(root, root / "cameras.json", "cameras.json").get("views", {})
            if not isinstance(cams, dict):
                raise ItemError("cameras.json: 'views' must map view names to cameras")
            cameras = cams
            for name, cam in cams.items():
                if isinstance(cam, dict) and "file" in cam:
                    path = safe_join(root, cam["file"])  # a camera file may name its image
                    images.setdefault(name, path)
                if name not in images:
                    errors.append({"view": name, "reason": f"missing view: cameras.json names {name} but no image exists"})
        meta = read_json_inside(root, root / "meta.json", "meta.json") if present(root / "meta.json") else {}
        gt = None
        if present(root / "gt" / "parts.json"):
            gt = read_json_inside(root, root / "gt" / "parts.json", "gt/parts.json").get("parts")
            if not isinstance(gt, dict):
                raise ItemError("gt/parts.json must hold {\"parts\": {id: {...}}}")
        views = []
        for name, image in sorted(images.items()):
            cam = cameras.get(name) or {}
            if not isinstance(cam, dict):
                errors.append({"view": name, "reason": f"inconsistent cameras: entry for {name} is not an object"})
                continue
            declared = (cam["width"], cam["height"]) if "width" in cam and "height" in cam else None
            views.append(SourceView(
                name=name, image=image, K=cam.get("K"), c2w=cam.get("c2w"), declared_size=declared,
                mask=_first_existing(root / "masks", name, (".png",)),
                depth=_first_existing(root / "depth", name, DEPTH_EXTS),
                gt_parts=_first_existing(root / "gt" / "parts", name, (".png",)) if gt is not None else None,
            ))
        if not views and not errors:
            errors.append({"view": "-", "reason": f"no view images ({', '.join(IMAGE_EXTS)}) in {object_id}/"
                           + _other_files_note(root)})
        return SourceObject(object_id=object_id, views=views, mass_kg=meta.get("mass_kg"), split=meta.get("split"),
                            gt_parts=gt, view_errors=errors, source=f"folder:{object_id}", root=root)

    @staticmethod
    def detect(src: Path) -> bool:
        return any(p.is_dir() for p in Path(src).iterdir())
