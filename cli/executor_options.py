"""`--executor local|ray` and the Ray options shared by the per-object stage commands.

Usage in a stage command:

    @executor_options
    def query(ws, ..., workers, executor, ray_address, cpus_per_worker, gpus_per_worker, quiet):
        run_stage(ws, stage, workers=workers, progress=not quiet,
                  **executor_kwargs(executor, ray_address, cpus_per_worker, gpus_per_worker))

Rasterize takes none of these: it is a single ordered writer of a fixed shard plan (docs/scale.md).
"""
from __future__ import annotations

from typing import Any

import click

from physlabel.cli.common import FiniteFloatRange
from physlabel.errors import UserError

EXECUTORS = ("local", "ray")


def executor_options(f):
    f = click.option("--gpus-per-worker", type=FiniteFloatRange(0), default=None, metavar="N",
                     help="ray: GPUs reserved for each worker actor (fractions share a GPU) [default: 0].")(f)
    f = click.option("--cpus-per-worker", type=FiniteFloatRange(0, min_open=True), default=None, metavar="N",
                     help="ray: CPUs reserved for each worker actor [default: 1].")(f)
    f = click.option("--ray-address", default=None, metavar="ADDRESS",
                     help="ray: cluster to join (HEAD:6379, 'auto' = the cluster this node is part of, "
                          "ray://HOST:10001); default: start a local Ray cluster.")(f)
    f = click.option("--executor", type=click.Choice(EXECUTORS), default="local", show_default=True,
                     help="local: this machine (--workers processes); ray: --workers Ray actors, "
                          "each holding the model once (pip install 'physlabel[ray]'; docs/scale.md).")(f)
    return f


def executor_kwargs(executor: str, ray_address: str | None, cpus_per_worker: float | None,
                    gpus_per_worker: float | None) -> dict[str, Any]:
    """Keyword arguments for run_stage: {"executor": "local"} or the Ray settings."""
    if executor != "ray":
        given = [opt for opt, value in (("--ray-address", ray_address), ("--cpus-per-worker", cpus_per_worker),
                                        ("--gpus-per-worker", gpus_per_worker)) if value is not None]
        if given:
            raise UserError(f"{', '.join(given)} only apply with --executor ray")
        return {"executor": "local"}
    return {"executor": "ray", "ray_address": ray_address,
            "cpus_per_worker": 1.0 if cpus_per_worker is None else float(cpus_per_worker),
            "gpus_per_worker": 0.0 if gpus_per_worker is None else float(gpus_per_worker)}
