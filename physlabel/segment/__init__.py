"""`physlabel segment`: foreground, then non-overlapping part maps per view (docs/segment.md).

Modules: foreground (mask or estimate), classical (weight-free backend), sam2 (SAM2
automatic masks through transformers), postprocess (shared clean-up), stage
(SegmentStage, segment()), preview (overlay PNGs).
"""
from __future__ import annotations


def __getattr__(name):  # lazy: importing a submodule does not pull in the stage
    if name in ("SegmentConfig", "SegmentStage", "segment"):
        from physlabel.segment import stage
        return getattr(stage, name)
    raise AttributeError(name)


__all__ = ["SegmentConfig", "SegmentStage", "segment"]
