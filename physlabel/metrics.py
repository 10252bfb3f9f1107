"""ADE, ALDE, APE and MnRE (as in the NeRF2Physics evaluation code), streamed.

    ADE  = mean |p - t|        ALDE = mean |ln p - ln t|
    APE  = mean |p - t| / t    MnRE = mean min(p/t, t/p)   (higher is better)

The log and ratio metrics need p, t > 0; pairs with a non-positive value count for ADE
only (n_positive says how many pairs the others use). Means are plain means over the
pairs added (pixels, or objects for mass): the caller states the aggregation.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class MetricAccumulator:
    n: int = 0
    n_positive: int = 0
    abs_err: float = 0.0
    log_err: float = 0.0
    pct_err: float = 0.0
    min_ratio: float = 0.0

    def add(self, pred, target) -> None:
        p = np.asarray(pred, dtype=np.float64).ravel()
        t = np.asarray(target, dtype=np.float64).ravel()
        ok = np.isfinite(p) & np.isfinite(t)
        p, t = p[ok], t[ok]
        self.n += p.size
        self.abs_err += float(np.abs(p - t).sum())
        pos = (p > 0) & (t > 0)
        pp, tt = p[pos], t[pos]
        self.n_positive += pp.size
        self.log_err += float(np.abs(np.log(pp) - np.log(tt)).sum())
        self.pct_err += float((np.abs(pp - tt) / tt).sum())
        self.min_ratio += float(np.minimum(pp / tt, tt / pp).sum())

    def result(self) -> dict[str, float | int | None]:
        def mean(total: float, n: int) -> float | None:
            return total / n if n else None
        return {"ADE": mean(self.abs_err, self.n), "ALDE": mean(self.log_err, self.n_positive),
                "APE": mean(self.pct_err, self.n_positive), "MnRE": mean(self.min_ratio, self.n_positive),
                "n": self.n, "n_positive": self.n_positive}


def metrics(pred, target) -> dict[str, float | int | None]:
    acc = MetricAccumulator()
    acc.add(pred, target)
    return acc.result()
