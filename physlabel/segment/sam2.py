"""SAM2 automatic mask generation through Hugging Face transformers (weights stay local).

The model comes from a local folder (`save_pretrained` layout) or a hub id already in the
local Hugging Face cache; nothing is ever downloaded (local_files_only). Heavy imports
happen in the builder, so the classical backend never imports torch or transformers.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from physlabel.errors import UserError
from physlabel.fsutil import model_folder_kind
from physlabel.segment.postprocess import masks_to_labels

HINT = ("pass --model with a local SAM2 folder (transformers save_pretrained layout) or a hub id "
        "already in the local Hugging Face cache, e.g. facebook/sam2.1-hiera-tiny fetched beforehand "
        "with `huggingface-cli download facebook/sam2.1-hiera-tiny`")

SAM2_MODEL_TYPES = ("sam2", "sam2_video")  # config.json model_type of the folders Sam2Model loads


@dataclass(frozen=True)
class Sam2Config:
    model: str | None = None
    points_per_side: int = 32
    points_per_batch: int = 64
    pred_iou_thresh: float = 0.88
    stability_score_thresh: float = 0.95
    device: str = "auto"  # auto = cuda when present, else cpu


def resolve_device(device: str) -> str:
    if device != "auto":
        return device
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


class Sam2Backend:
    """Callable backend: (rgb, fg, depth) -> (raw labels, scores)."""

    def __init__(self, cfg: Sam2Config):
        if not cfg.model:
            raise UserError(f"the sam2 backend needs a model: {HINT}")
        try:
            from transformers import Sam2Model, Sam2Processor, pipeline
        except ImportError as exc:
            raise UserError(f"the sam2 backend needs transformers >= 4.56 with SAM2 and torchvision "
                            f"(pip install 'physlabel[hf]'): {exc}") from None
        os.environ.setdefault("HF_HUB_OFFLINE", "1")
        source = cfg.model
        local = Path(source).expanduser()
        if local.exists():
            if not (local / "config.json").is_file():
                raise UserError(f"SAM2 model folder {local} has no config.json; {HINT}")
            kind = model_folder_kind(local)
            if kind is not None and kind.split()[0] not in SAM2_MODEL_TYPES:
                raise UserError(f"model folder {local} holds a {kind} model; the sam2 backend needs a SAM2 model "
                                f"(model_type {' or '.join(SAM2_MODEL_TYPES)}, Sam2Model); {HINT}")
            source = str(local)
        elif source.startswith((".", "/", "~")) or os.sep in source and source.count("/") > 1:
            raise UserError(f"SAM2 model folder {source} does not exist; {HINT}")
        try:
            model = Sam2Model.from_pretrained(source, local_files_only=True)
            processor = Sam2Processor.from_pretrained(source, local_files_only=True)
        except (OSError, ValueError) as exc:
            raise UserError(f"SAM2 model {cfg.model!r} is not available locally ({str(exc).splitlines()[0][:160]}); {HINT}") from None
        self.device = resolve_device(cfg.device)
        model.eval()
        self.pipe = pipeline("mask-generation", model=model, image_processor=processor.image_processor,
                             device=self.device)
        self.cfg = cfg

    def masks(self, rgb: np.ndarray) -> tuple[list[np.ndarray], list[float]]:
        from PIL import Image

        out = self.pipe(Image.fromarray(rgb), points_per_crop=self.cfg.points_per_side,
                        points_per_batch=self.cfg.points_per_batch,
                        pred_iou_thresh=self.cfg.pred_iou_thresh,
                        stability_score_thresh=self.cfg.stability_score_thresh)
        masks = [np.asarray(m, bool) for m in out.get("masks", [])]
        scores = [float(s) for s in np.asarray(out.get("scores", []), np.float64).ravel()]
        return masks, scores

    def __call__(self, rgb: np.ndarray, fg: np.ndarray, depth: np.ndarray | None = None):
        masks, scores = self.masks(rgb)
        masks = [m for m in masks if m.shape == fg.shape]
        return masks_to_labels(masks, scores, fg)
