"""From image files to Subjects, and what `ask` and `describe` write per image.

`Session` holds what every image shares: the trained predictor, the segmenter (the segment
stage's classical or SAM2 backend), the material table and the cached model client (the
cache lives in OUT/cache/vlm-<host>.sqlite, like a workspace's). Per image, `DIR/<name>/`
(predict.output_names) gets `regions.json` (the table), `regions.png` (the numbered
regions), and `caption.txt` + `describe.json` or `conversation.json`.
"""
from __future__ import annotations

import socket
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from physlabel.ask.conversation import Subject
from physlabel.ask.table import build_table, region_picture
from physlabel.fsutil import atomic_write_bytes, atomic_write_json
from physlabel.material_table import MaterialTable, load_table
from physlabel.predict import Predictor, load_input, regions_of
from physlabel.query.panels import encode
from physlabel.vlm.base import backend_identity, build_backend
from physlabel.vlm.cache import CallCache
from physlabel.vlm.client import VLMClient

SENT_SIDE = 768  # longest side of the images sent to the model


def build_client(backend: str, options: dict[str, Any], cache_dir: str | Path | None, prompt_version: str) -> VLMClient:
    """The cached client; an http server is checked first (one line if it is down or lacks the model)."""
    model = build_backend(backend, **options)
    if backend == "http":
        model.check_server()
    cache = CallCache(Path(cache_dir) / f"vlm-{socket.gethostname()}.sqlite") if cache_dir else None
    # our own grounding retry replaces the client's (which would repeat the same request)
    return VLMClient(model, cache, prompt_version=prompt_version, answer_retries=0,
                     identity=backend_identity(backend, options))


def _fit(rgb: np.ndarray, side: int = SENT_SIDE) -> np.ndarray:
    scale = side / max(rgb.shape[:2])
    if scale >= 1:
        return rgb
    size = (max(1, round(rgb.shape[1] * scale)), max(1, round(rgb.shape[0] * scale)))
    return cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)


class Session:
    def __init__(self, run: str | Path, *, segment: Any = None, materials: MaterialTable | None = None,
                 device: str = "auto", preprocess: str = "crop"):
        self.predictor = Predictor(run, device=device, preprocess=preprocess)
        self.segment = segment  # a segment.stage.SegmentConfig; None: classical
        self.materials = materials or load_table()

    def prepare(self, path: str | Path, name: str) -> tuple[Subject, np.ndarray]:
        """(the subject, the numbered-regions picture); ItemError when the image cannot be predicted."""
        rgb, fg, source = load_input(Path(path), self.predictor.preprocess)
        pred = self.predictor.predict([rgb], [fg])[0]
        regions = regions_of(rgb, pred.mask, self.segment)
        backend = self.segment.effective_backend if self.segment is not None else "classical"
        table, numbered = build_table(pred, regions, self.materials, self.predictor.train_ranges,
                                      image=str(path), foreground=source, segmenter=backend)
        picture = region_picture(rgb, numbered)
        images = [encode(_fit(rgb))[0], encode(_fit(picture))[0]]
        return Subject(name=name, image=str(path), table=table, images=images), picture


def write_subject(dest: Path, subject: Subject, picture: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))
    atomic_write_bytes(dest / "regions.png", buf.tobytes())
    atomic_write_json(dest / "regions.json", subject.table)
