"""The composite: all views of an object tiled into one image, every part outlined and tagged
"V<k>.P<p>" so a model can compare the same physical part across views."""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from physlabel.imageio import part_ids_in
from physlabel.refine.correspondence import ViewParts


@dataclass
class Composite:
    image: np.ndarray  # RGB
    tags: dict[str, str]  # "V3" -> view name


def view_tag(index: int) -> str:
    return f"V{index}"


def _crop_square(view: ViewParts) -> tuple[np.ndarray, np.ndarray]:
    ys, xs = np.nonzero(view.parts > 0)
    H, W = view.parts.shape
    if ys.size == 0:
        return view.rgb, view.parts
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    side = int(max(x1 - x0, y1 - y0) * 1.1) + 2
    cx, cy = (x0 + x1) // 2, (y0 + y1) // 2
    x, y = cx - side // 2, cy - side // 2
    rgb = np.full((side, side, 3), 255, np.uint8)
    parts = np.zeros((side, side), view.parts.dtype)
    sx0, sy0, sx1, sy1 = max(x, 0), max(y, 0), min(x + side, W), min(y + side, H)
    rgb[sy0 - y:sy1 - y, sx0 - x:sx1 - x] = view.rgb[sy0:sy1, sx0:sx1]
    parts[sy0 - y:sy1 - y, sx0 - x:sx1 - x] = view.parts[sy0:sy1, sx0:sx1]
    return rgb, parts


def build_composite(views: list[ViewParts], *, tile: int = 320, labels: dict[tuple[str, int], str] | None = None) -> Composite:
    """Tile the views; `labels` (view, part) -> text draws materials instead of tags (previews)."""
    cols = math.ceil(math.sqrt(len(views)))
    rows = math.ceil(len(views) / cols)
    canvas = np.full((rows * tile, cols * tile, 3), 255, np.uint8)
    tags = {}
    font = cv2.FONT_HERSHEY_SIMPLEX
    scale = max(0.35, tile / 640)
    for k, view in enumerate(views):
        tag = view_tag(k)
        tags[tag] = view.name
        rgb, parts = _crop_square(view)
        rgb = cv2.resize(rgb, (tile, tile), interpolation=cv2.INTER_AREA)
        parts = cv2.resize(parts.astype(np.int32), (tile, tile), interpolation=cv2.INTER_NEAREST)
        for p in part_ids_in(parts):
            mask = (parts == p).astype(np.uint8)
            contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            cv2.drawContours(rgb, contours, -1, (255, 40, 40), 1)
            # the tag goes at the part's most interior point, so it sits on the part
            dist = cv2.distanceTransform(mask, cv2.DIST_L2, 3)
            y, x = np.unravel_index(int(dist.argmax()), dist.shape)
            text = labels.get((view.name, p), "") if labels else f"{tag}.P{p}"
            (tw, th), _ = cv2.getTextSize(text, font, scale, 1)
            org = (int(np.clip(x - tw // 2, 0, tile - tw)), int(np.clip(y + th // 2, th, tile - 1)))
            cv2.putText(rgb, text, org, font, scale, (0, 0, 0), 3, cv2.LINE_AA)
            cv2.putText(rgb, text, org, font, scale, (255, 255, 255), 1, cv2.LINE_AA)
        cv2.putText(rgb, tag, (4, int(18 * scale / 0.5)), font, scale * 1.2, (0, 0, 160), 2, cv2.LINE_AA)
        r, c = divmod(k, cols)
        canvas[r * tile:(r + 1) * tile, c * tile:(c + 1) * tile] = rgb
        cv2.rectangle(canvas, (c * tile, r * tile), ((c + 1) * tile - 1, (r + 1) * tile - 1), (200, 200, 200), 1)
    return Composite(image=canvas, tags=tags)


def refine_schema(vocabulary: list[str], tags: list[str], *, max_part: int, max_items: int) -> dict[str, Any]:
    """The corrections answer: at most one entry per (view, part) of the composite, part ids
    bounded, so the answer has a bounded length (vlm/constrain.py sizes max_tokens from it)."""
    return {
        "type": "object",
        "properties": {"corrections": {"type": "array", "maxItems": max(int(max_items), 0), "items": {
            "type": "object",
            "properties": {"view": {"type": "string", "enum": list(tags)},
                           "part": {"type": "integer", "minimum": 1, "maximum": max(int(max_part), 1)},
                           "material": {"type": "string", "enum": list(vocabulary)}},
            "required": ["view", "part", "material"], "additionalProperties": False}}},
        "required": ["corrections"], "additionalProperties": False,
    }


def parse_corrections(text: str, tags: dict[str, str], parts_of: dict[str, set[int]],
                      vocabulary: list[str]) -> tuple[list[dict[str, Any]] | None, list[str]]:
    """Valid corrections (view names resolved) and the reasons entries were dropped.
    None when the answer as a whole is unusable."""
    from physlabel.vlm.schema import parse_json_text

    try:
        obj = parse_json_text(text)
    except (json.JSONDecodeError, TypeError):
        return None, ["answer is not JSON"]
    items = obj.get("corrections") if isinstance(obj, dict) else obj if isinstance(obj, list) else None
    if not isinstance(items, list):
        return None, ["answer has no corrections list"]
    good, dropped = [], []
    for item in items:
        if not isinstance(item, dict):
            dropped.append("entry is not an object")
            continue
        tag, part, material = item.get("view"), item.get("part"), item.get("material")
        view = tags.get(str(tag)) if tag is not None else None
        if view is None:
            dropped.append(f"unknown view {tag!r}")
        elif isinstance(part, bool) or not isinstance(part, int) or part not in parts_of.get(view, set()):
            dropped.append(f"unknown part {part!r} in {tag}")
        elif material not in vocabulary:
            dropped.append(f"material {material!r} is not in the vocabulary")
        else:
            good.append({"view": view, "part": part, "material": material})
    return good, dropped
