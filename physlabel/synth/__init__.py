"""Synthetic multi-view object corpus with exact ground truth (`physlabel synth`).

See docs/synth.md. The entry point is :func:`synthesize`.
"""
from physlabel.synth.corpus import SynthSummary, synthesize

__all__ = ["SynthSummary", "synthesize"]
