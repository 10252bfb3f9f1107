"""Backend options shared by `physlabel query` and `physlabel refine`."""
from __future__ import annotations

from typing import Any

import click

from physlabel.cli.common import FiniteFloatRange, device_option
from physlabel.vlm.base import BACKENDS
from physlabel.vlm.http import DEFAULT_KEY_ENV, DIALECTS


def vlm_options(f):
    options = [
        click.option("--backend", type=click.Choice(BACKENDS), default="mock", show_default=True,
                     help="http: an OpenAI-compatible server; local: a transformers model in-process; "
                          "mock: no model (ground truth with --noise, else a colour rule), for tests and benchmarks."),
        click.option("--url", default=None, help="http: server base URL, e.g. http://127.0.0.1:8000 (vLLM)."),
        click.option("--model", default=None, help="http: the server's model name; local: a local model folder."),
        click.option("--dialect", type=click.Choice(DIALECTS), default="openai", show_default=True,
                     help="http: structured-output dialect of the server."),
        click.option("--api-key-env", default=DEFAULT_KEY_ENV, show_default=True,
                     help="http: environment variable holding the API key (never logged or stored)."),
        click.option("--concurrency", type=click.IntRange(1), default=8, show_default=True, help="http: requests in flight."),
        click.option("--rps", type=FiniteFloatRange(min=0, min_open=True), default=None, help="http: requests-per-second cap."),
        click.option("--connect-timeout", type=FiniteFloatRange(0, min_open=True), default=10.0, show_default=True,
                     help="http: seconds."),
        click.option("--read-timeout", type=FiniteFloatRange(0, min_open=True), default=120.0, show_default=True,
                     help="http: seconds."),
        click.option("--max-retries", type=click.IntRange(0), default=4, show_default=True,
                     help="http: retries on connection errors, timeouts, 5xx and 429."),
        device_option(default=None, help="local: torch device (default cuda when present)."),
        click.option("--noise", type=FiniteFloatRange(0, 1), default=0.0, show_default=True,
                     help="mock: probability of a plausible wrong material."),
        click.option("--seed", type=click.IntRange(0), default=0, show_default=True, help="mock: seed."),
    ]
    for option in reversed(options):
        f = option(f)
    return f


VLM_OPTION_NAMES = ("backend", "url", "model", "dialect", "api_key_env", "concurrency", "rps", "connect_timeout",
                    "read_timeout", "max_retries", "device", "noise", "seed")


def pop_vlm_options(opts: dict[str, Any]) -> dict[str, Any]:
    """Take the options vlm_options added out of a command's keyword arguments."""
    return {name: opts.pop(name) for name in VLM_OPTION_NAMES}


def backend_options(*, backend: str, url, model, dialect, api_key_env, concurrency, rps, connect_timeout,
                    read_timeout, max_retries, device, noise, seed, table=None) -> dict[str, Any]:
    """The keyword arguments of the chosen backend's constructor."""
    if backend == "http":
        return {"url": url, "model": model, "dialect": dialect, "api_key_env": api_key_env, "concurrency": concurrency,
                "rps": rps, "connect_timeout": connect_timeout, "read_timeout": read_timeout, "max_retries": max_retries}
    if backend == "local":
        if not model:
            from physlabel.errors import UserError
            raise UserError("--model is required with --backend local (a local model folder)")
        return {"model": model, "device": device}
    return {"noise": noise, "seed": seed, "table": table}
