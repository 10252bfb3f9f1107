"""NeRF2Physics ABO-500 scenes (docs/layouts.md, `abo500`)."""
from __future__ import annotations

from pathlib import Path

from physlabel.errors import ItemError, UserError
from physlabel.fsutil import inside, safe_join
from physlabel.ingest.common import SourceObject, SourceView, flip_yz_axes, present, read_json_inside, read_source_json

_SPLIT_NAMES = {"train": "train", "val": "validation", "validation": "validation", "test": "test"}


class Abo500Layout:
    name = "abo500"

    def __init__(self, src: Path):
        self.src = Path(src)
        self._splits: dict[str, str] | None = None
        self._weights: dict[str, float] | None = None

    @staticmethod
    def detect(src: Path) -> bool:
        return (Path(src) / "scenes").is_dir() and (Path(src) / "splits.json").is_file()

    def preload(self) -> None:
        """Read the files every object shares, so a bad one stops the ingest before any object."""
        try:
            inside(self.src, self.src / "scenes")
        except ItemError as exc:
            raise UserError(f"{self.src}: {exc}") from None
        self.splits()
        self.weights()

    def list_objects(self) -> list[str]:
        return sorted(p.name for p in (self.src / "scenes").iterdir() if p.is_dir())

    def splits(self) -> dict[str, str]:
        if self._splits is None:
            self._splits = {}
            path = self.src / "splits.json"
            if present(path):
                doc = read_source_json(self.src, path)
                for key, scenes in doc.items():
                    split = _SPLIT_NAMES.get(key)
                    if split and (not isinstance(scenes, list) or not all(isinstance(s, str) for s in scenes)):
                        raise UserError(f"{path}: {key!r} must list scene names; fix or remove it and rerun")
                    for scene in scenes if split else []:
                        self._splits[scene] = split
        return self._splits

    def weights(self) -> dict[str, float]:
        if self._weights is None:
            path = self.src / "filtered_product_weights.json"
            self._weights = read_source_json(self.src, path) if present(path) else {}
            for item, kg in self._weights.items():
                if isinstance(kg, bool) or not isinstance(kg, (int, float)):
                    raise UserError(f"{path}: the weight of {item!r} is {kg!r}, not a number in kg; "
                                    "fix or remove it and rerun")
        return self._weights

    def load_object(self, object_id: str) -> SourceObject:
        root = safe_join(self.src / "scenes", object_id)
        tf = read_json_inside(root, root / "transforms.json", "transforms.json")
        frames = tf.get("frames")
        if not isinstance(frames, list):
            raise ItemError("transforms.json has no list of frames")
        views, errors = [], []
        for i, frame in enumerate(frames):
            try:
                image = safe_join(root, frame["file_path"])
            except (ItemError, KeyError, TypeError) as exc:
                errors.append({"view": f"frame{i}", "reason": f"frame {i}: {exc}"})
                continue
            name = image.stem
            try:
                fx, fy = frame.get("fl_x", tf["fl_x"]), frame.get("fl_y", tf["fl_y"])
                cx, cy = frame.get("cx", tf["cx"]), frame.get("cy", tf["cy"])
                c2w = flip_yz_axes(frame["transform_matrix"])
            except (KeyError, ValueError, TypeError):
                errors.append({"view": name, "reason": f"inconsistent cameras: frame {i} lacks intrinsics or transform_matrix"})
                continue
            w, h = frame.get("w", tf.get("w")), frame.get("h", tf.get("h"))
            views.append(SourceView(name=name, image=image, K=[[fx, 0, cx], [0, fy, cy], [0, 0, 1]], c2w=c2w,
                                    declared_size=(w, h) if w and h else None))
        item_id = object_id.split("_")[0]
        mass = self.weights().get(item_id)
        return SourceObject(object_id=object_id, views=views, mass_kg=float(mass) if mass is not None else None,
                            split=self.splits().get(object_id), view_errors=errors, source=f"abo500:{object_id}",
                            root=root)
