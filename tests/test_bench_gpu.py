"""benchmarks/bench_gpu.py in its CPU smoke mode: the GPU run takes the same code path."""
import importlib.util
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_gpu.py"


@pytest.mark.parametrize("views", [1, 2])
def test_bench_gpu_small_mode_measures_every_figure(views):
    spec = importlib.util.spec_from_file_location("bench_gpu", SCRIPT)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    lines = []
    res = bench.run(small=True, device="cpu", iters=1, steps=1, batch_size=2, views=views, report=lines.append)
    for key in ("latency_s", "aggregator_latency_s", "train_steps_per_s_no_cache", "train_steps_per_s_cache"):
        assert res[key] > 0, key
    assert res["cache_bytes_per_image"] > 0 and res["latency_peak_gib"] is None   # no GPU memory on the CPU
    assert any("latency per 56x56 image" in ln for ln in lines) and res["config"] == "tiny"
