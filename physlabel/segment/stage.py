"""SegmentStage: per object, per view: foreground, backend, post-processing, files, record."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from physlabel.errors import ItemError, UserError
from physlabel.fsutil import names_in, prune_unnamed, write_beside
from physlabel.identity import model_identity
from physlabel.imageio import load_depth, load_mask, read_rgb, write_label_png
from physlabel.segment.classical import ClassicalConfig, segment_classical
from physlabel.segment.foreground import MASK_HINT, estimate_foreground
from physlabel.segment.geometry import look_at_point, world_to_camera
from physlabel.segment.postprocess import PostConfig, clean_part_map
from physlabel.segment.sam2 import Sam2Config
from physlabel.workspace import Workspace

BACKENDS = ("classical", "sam2")


@dataclass(frozen=True)
class SegmentConfig:
    backend: str | None = None  # None: sam2 when a model is given, else classical
    classical: ClassicalConfig = field(default_factory=ClassicalConfig)
    sam2: Sam2Config = field(default_factory=Sam2Config)
    post: PostConfig = field(default_factory=PostConfig)
    use_depth: bool = True
    preview: bool = False

    @property
    def effective_backend(self) -> str:
        backend = self.backend or ("sam2" if self.sam2.model else "classical")
        if backend not in BACKENDS:
            raise UserError(f"unknown segment backend {backend!r} (choose from {', '.join(BACKENDS)})")
        return backend


_BACKEND_CACHE: dict[Any, Any] = {}  # one model per process (workers build their own)


def get_backend(cfg: SegmentConfig):
    backend = cfg.effective_backend
    if backend == "classical":
        return lambda rgb, fg, depth=None, K=None: segment_classical(rgb, fg, depth, cfg.classical, K=K)
    key = (backend, cfg.sam2)
    if key not in _BACKEND_CACHE:
        from physlabel.segment.sam2 import Sam2Backend

        _BACKEND_CACHE[key] = Sam2Backend(cfg.sam2)
    return _BACKEND_CACHE[key]


def view_foreground(ws: Workspace, object_id: str, view: dict, rgb: np.ndarray,
                    depth: np.ndarray | None = None, look_at: np.ndarray | None = None) -> tuple[np.ndarray, str]:
    """The view's mask, else the estimated foreground; `look_at`: the world point the
    object's cameras look at (geometry.look_at_point), which picks the object in scene depth."""
    size = (rgb.shape[1], rgb.shape[0])
    if view.get("mask"):
        return load_mask(ws.object_file(object_id, view["mask"]), size), "mask"
    target = world_to_camera(look_at, view["c2w"]) if look_at is not None and view.get("c2w") else None
    return estimate_foreground(rgb, depth, view.get("K"), target=target), "estimated"


class UnreadableView(ItemError):
    """The view's image could not be read from disk (missing, no permission, I/O error): unlike
    a bad image it may read next time, so its object's record is kept as incomplete."""


def segment_view(ws: Workspace, object_id: str, view: dict, cfg: SegmentConfig, backend,
                 look_at: np.ndarray | None = None) -> tuple[dict, np.ndarray, np.ndarray]:
    name = view["name"]
    try:
        rgb = read_rgb(ws.object_file(object_id, view["image"]))
    except OSError as exc:
        raise UnreadableView(f"image of view {name} is unreadable ({exc.strerror or exc})") from None
    except ItemError as exc:
        raise ItemError(f"image of view {name} is unreadable ({exc})") from None
    if float(rgb.reshape(-1, 3).std(0).max()) < 1.0:
        raise ItemError("the image is a single colour (nothing to segment)")
    depth = None
    if cfg.use_depth and view.get("depth"):
        depth = load_depth(ws.object_file(object_id, view["depth"]), (rgb.shape[1], rgb.shape[0]))
    fg, fg_source = view_foreground(ws, object_id, view, rgb, depth, look_at)
    if not fg.any():
        raise ItemError(f"empty foreground ({fg_source})" + (f"; {MASK_HINT}" if fg_source == "estimated" else ""))
    if depth is not None and cfg.effective_backend == "classical":
        raw, scores = backend(rgb, fg, depth, K=view.get("K"))  # normals need the intrinsics
    else:
        raw, scores = backend(rgb, fg, depth)
    parts, info = clean_part_map(raw, fg, cfg.post.for_backend(cfg.effective_backend), scores)
    folder = ws.object_dir(object_id) / "segment"
    # beside the maps of the record in force, not over them (fsutil.write_beside)
    parts_file = write_beside(folder, f"{name}.parts", ".png", write_label_png(parts))
    fg_file = write_beside(folder, f"{name}.fg", ".png", write_label_png(fg.astype(np.uint8) * 255))
    entry = {"status": "ok", "parts": f"segment/{parts_file}", "foreground": f"segment/{fg_file}",
             "foreground_source": fg_source, "info": info,
             # readers then need only the part map (labels.read_part_map)
             "parts_cover_foreground": not bool((fg & (parts == 0)).any())}
    if cfg.effective_backend == "sam2" and no_part_masks(raw, fg):
        entry["no_part_masks"] = NO_PART_MASKS  # the view is one part: say so, never pass it as segmented
    return entry, rgb, parts


NO_PART_MASKS = "SAM2 returned no part masks for this view (at most the whole object): one part"


def no_part_masks(raw: np.ndarray, fg: np.ndarray) -> bool:
    """True when the backend's masks name nothing smaller than the whole object: no label,
    or one label covering (nearly) all of the foreground."""
    ids, counts = np.unique(raw[fg], return_counts=True)
    counts = counts[ids > 0]
    return counts.size == 0 or (counts.size == 1 and counts[0] >= 0.9 * fg.sum())


def views_without_parts(ws: Workspace) -> dict[str, list[str]]:
    """object id -> views whose SAM2 masks held no parts (the segment records' flag)."""
    out = {}
    for object_id, rec in ws.iter_records("segment"):
        flagged = [name for name, v in rec.get("views", {}).items() if v.get("no_part_masks")]
        if flagged:
            out[object_id] = flagged
    return out


@dataclass(frozen=True)
class SegmentStage:
    cfg: SegmentConfig = field(default_factory=SegmentConfig)
    name: str = "segment"
    upstream: str = "ingest"

    def summary(self, ws: Workspace) -> dict[str, Any]:
        flagged = views_without_parts(ws)
        return {"views_without_part_masks": sum(len(v) for v in flagged.values()),
                "objects_with_views_without_part_masks": sorted(flagged)}

    def config(self) -> dict[str, Any]:
        backend = self.cfg.effective_backend
        out: dict[str, Any] = {"backend": backend, "post": asdict(self.cfg.post.for_backend(backend)),
                               "use_depth": self.cfg.use_depth}
        out[backend] = asdict(self.cfg.classical if backend == "classical" else self.cfg.sam2)
        if backend == "sam2":  # the model is known by its weights, not its folder name
            out["sam2"].update(model_identity(self.cfg.sam2.model))
            out["sam2"].pop("device")  # where it runs does not change the masks we keep
        return out

    def process(self, ws: Workspace, object_id: str) -> dict[str, Any]:
        record = ws.object_record(object_id)
        backend = get_backend(self.cfg)
        views: dict[str, dict] = {}
        previews, unread = [], []
        look_at = look_at_point([v.get("c2w") for v in record.get("views", [])])
        for view in record.get("views", []):
            try:
                entry, rgb, parts = segment_view(ws, object_id, view, self.cfg, backend, look_at)
                previews.append((view["name"], rgb, parts))
            except ItemError as exc:
                entry = {"status": "failed", "reason": str(exc)}
                if isinstance(exc, UnreadableView):
                    unread.append(str(exc))
            views[view["name"]] = entry
        if not previews:
            reasons = sorted({v["reason"] for v in views.values()})
            raise ItemError(f"all {len(views)} views failed: {'; '.join(reasons)[:200]}" if views else "object has no views")
        if self.cfg.preview:
            from physlabel.segment.preview import write_preview

            write_preview(ws.object_dir(object_id) / "segment" / "preview.png", previews)
        cfg = self.config()
        out = {"views": views, "backend": cfg["backend"], "params": cfg}
        if unread:  # kept for the views that worked; the next run tries the object again
            out["incomplete"] = f"{len(unread)} view(s) could not be read: {unread[0]}"
        return out

    def prune(self, ws: Workspace, object_id: str, produced: dict[str, Any]) -> None:
        """Once the new record is written: remove the view maps it does not name (an
        earlier result's, or those of a redo that was killed)."""
        named = names_in(produced.get("views", {}).values(), ("parts", "foreground"))
        prune_unnamed(ws.object_dir(object_id) / "segment", named, lambda name: ".parts." in name or ".fg." in name)


def segment(ws: Workspace, cfg: SegmentConfig = SegmentConfig(), *, force: bool = False, workers: int = 1,
            progress: bool = True, **executor: Any):
    """Run the segment stage; `executor` options go to run_stage (executor="ray", ...)."""
    from physlabel.stages.runner import run_stage

    if cfg.effective_backend == "sam2" and executor.get("executor", "local") == "local" and workers <= 1:
        get_backend(cfg)  # this process segments: a missing model is a UserError before any object
        # (worker processes and Ray actors load their own; a load failure there stops the run with its cause)
    return run_stage(ws, SegmentStage(cfg), force=force, workers=workers, progress=progress, **executor)
