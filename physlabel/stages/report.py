"""What one item's run comes to, how failures are classified, and a stage's counters.

Every executor (sequential, process or thread pool, Ray) and every item runner (ingest,
the per-object stages, rasterize) speaks in these terms, so this module imports nothing
else of the stages package.
"""
from __future__ import annotations

import collections
from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple

from physlabel.errors import ItemError, TransientError

DONE, SKIPPED, FAILED, WAITING, PARTIAL = "done", "skipped", "failed", "waiting", "partial"

# Failure kinds: bad data (fix the input), an outside service (rerun when it is back),
# a bug (report it). The last two make the command exit non-zero.
ITEM, TRANSIENT, UNEXPECTED = "item", "transient", "unexpected"


class Outcome(NamedTuple):
    status: str
    reason: str | None = None
    kind: str | None = None  # for FAILED and PARTIAL


def describe_exception(exc: BaseException) -> str:
    """One-line reason for a record; unexpected errors keep their type for bug reports."""
    if isinstance(exc, ItemError):
        return str(exc).splitlines()[0][:300] if str(exc) else type(exc).__name__
    if isinstance(exc, OSError) and exc.strerror:
        return f"{exc.strerror}: {exc.filename}" if exc.filename else exc.strerror
    return f"unexpected {type(exc).__name__}: {exc}".splitlines()[0][:300]


def failure_kind(exc: BaseException) -> str:
    if isinstance(exc, TransientError):
        return TRANSIENT
    if isinstance(exc, (ItemError, OSError)):
        return ITEM
    return UNEXPECTED


@dataclass
class StageReport:
    stage: str
    counts: collections.Counter = field(default_factory=collections.Counter)
    reasons: collections.Counter = field(default_factory=collections.Counter)
    kinds: collections.Counter = field(default_factory=collections.Counter)  # failure kind -> objects
    seconds: float = 0.0

    def add(self, outcome: Outcome) -> None:
        self.counts[outcome.status] += 1
        if outcome.status in (FAILED, PARTIAL):
            if outcome.reason:
                self.reasons[outcome.reason] += 1
            self.kinds[outcome.kind or ITEM] += 1

    @property
    def exit_code(self) -> int:
        """1 when an object failed for a reason a rerun can fix (a server) or a bug; bad
        input alone is recorded and exits 0, as the run did all that could be done."""
        return 1 if self.kinds[TRANSIENT] or self.kinds[UNEXPECTED] else 0

    def summary(self) -> str:
        c = self.counts
        text = (f"{self.stage}: {c[DONE]} done, {c[SKIPPED]} already finished, {c[FAILED]} failed"
                + (f", {c[PARTIAL]} incomplete (retried next run)" if c[PARTIAL] else "")
                + (f", {c[WAITING]} waiting for upstream" if c[WAITING] else "")
                + f" ({self.seconds:.1f} s)")
        if self.reasons:
            top = "; ".join(f"{n}x {r}" for r, n in self.reasons.most_common(3))
            text += f"\n  failures: {top}"
        if self.kinds[TRANSIENT]:
            text += (f"\n  {self.kinds[TRANSIENT]} objects failed for a reason that may pass (the model server, "
                     "a file that could not be read); rerun to try them again")
        if self.kinds[UNEXPECTED]:
            text += f"\n  {self.kinds[UNEXPECTED]} objects hit an unexpected error (a bug; -vv shows the traceback)"
        return text

    def as_dict(self) -> dict[str, Any]:
        return {"stage": self.stage, "counts": dict(self.counts), "seconds": round(self.seconds, 3),
                "failure_kinds": dict(self.kinds), "failure_reasons": dict(self.reasons.most_common(20))}


def make_tally(report: StageReport, bar) -> Callable[[Outcome], None]:
    """Count one item's outcome into the report and the progress bar (shared by executors)."""
    def tally(outcome: Outcome) -> None:
        report.add(Outcome(*outcome))  # Ray hands back plain tuples
        bar.update(1)
        bar.set_postfix(done=report.counts[DONE], failed=report.counts[FAILED], refresh=False)
    return tally
