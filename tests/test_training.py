"""Training: losses, streaming data, tiny model beating a constant baseline, resume, cache."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from physlabel.errors import UserError
from physlabel.model.physvggt import CONFIGS
from physlabel.training.checkpoint import load_model
from physlabel.training.config import TrainConfig
from physlabel.training.data import ShardStream, make_loader
from physlabel.training.losses import mass_loss, ranking_loss, reconstruction_loss, total_loss, valid_targets
from physlabel.training.loop import train
from physlabel.training.normalise import denormalise_maps, normalise_maps
from physlabel.training.synthetic import write_synthetic_shards


@pytest.fixture(scope="module")
def small_shards(tmp_path_factory) -> Path:
    return write_synthetic_shards(tmp_path_factory.mktemp("shards") / "data", train=24, validation=8, size=32, seed=3)


def _batch(b=2, h=8, w=8):
    g = torch.Generator().manual_seed(0)
    target = torch.rand(b, 4, h, w, generator=g)
    fg = torch.zeros(b, h, w, dtype=torch.bool)
    fg[:, 2:6, 2:6] = True
    target[:, :, 2, 2] = float("nan")                                # unlabelled foreground pixel
    return {"target": target, "fg": fg, "log_mass": torch.tensor([1.0, float("nan")])}


def test_masked_and_invalid_pixels_contribute_nothing():
    batch = _batch()
    cfg = TrainConfig(rank_pairs=256)
    pred = torch.rand(2, 4, 8, 8, requires_grad=True)
    out = {"maps": pred, "log_mass": torch.zeros(2, requires_grad=True)}
    loss, _ = total_loss(out, batch, cfg, generator=torch.Generator().manual_seed(1))
    loss.backward()
    outside = ~batch["fg"][:, None].expand_as(pred) | torch.isnan(batch["target"])
    assert pred.grad[outside].abs().max() == 0 and pred.grad[~outside].abs().sum() > 0
    # Changing predictions at background / invalid pixels leaves the loss unchanged.
    pred2 = pred.detach().clone()
    pred2[outside] = 0.99
    loss2, _ = total_loss({"maps": pred2, "log_mass": out["log_mass"]}, batch, cfg,
                          generator=torch.Generator().manual_seed(1))
    assert torch.isclose(loss.detach(), loss2)


def test_no_foreground_mask_counts_background():
    batch = _batch()
    target, valid = valid_targets(batch["target"], batch["fg"], foreground_mask=False)
    assert valid[:, :, 0, 0].all() and (target[:, :, 0, 0] == 0).all()
    assert not valid[:, :, 2, 2].any()                                # NaN foreground stays invalid


def test_reconstruction_charbonnier_and_l1():
    t = torch.zeros(1, 4, 2, 2)
    v = torch.ones(1, 4, 2, 2, dtype=torch.bool)
    p = torch.full((1, 4, 2, 2), 0.5)
    assert torch.allclose(reconstruction_loss(p, t, v, kind="l1"), torch.full((4,), 0.5))
    assert torch.allclose(reconstruction_loss(p, t, v, kind="charbonnier", eps=1e-3), torch.full((4,), 0.5), atol=1e-5)


def test_ranking_pairs_below_threshold_are_dropped():
    v = torch.ones(1, 4, 4, 4, dtype=torch.bool)
    flat = torch.full((1, 4, 4, 4), 0.5)
    flat[..., :2, :] += 0.015                                         # differences 0.015 < eps 0.02
    pred = torch.rand(1, 4, 4, 4, requires_grad=True)
    loss = ranking_loss(pred, flat, v, pairs=512, eps=0.02)
    assert torch.equal(loss, torch.zeros(4))
    step = torch.zeros(1, 4, 4, 4)
    step[..., :2, :] = 1.0                                            # two clearly ordered regions
    good = ranking_loss(step.clone(), step, v, pairs=512, eps=0.02)
    bad = ranking_loss(1 - step, step, v, pairs=512, eps=0.02)
    assert (good < 0.01).all() and (bad > 5).all()                   # softplus(+-1/0.1)


def test_mass_loss_ignores_samples_without_mass():
    pred = torch.tensor([2.0, 100.0])
    assert float(mass_loss(pred, torch.tensor([1.5, float("nan")]))) == pytest.approx(0.5)
    assert float(mass_loss(pred, torch.tensor([float("nan")] * 2))) == 0.0


def test_stream_splits_row_groups_across_workers(small_shards):
    files = sorted(small_shards.glob("train-*.parquet"))
    ds = ShardStream(files=files, crop=28, norm=TrainConfig().normalisation(), split="train", shuffle_buffer=4)
    keys = [k for b in make_loader(ds, batch_size=5, num_workers=2, drop_last=False) for k in b["key"]]
    assert len(keys) == 24 and len(set(keys)) == 24                 # each row exactly once
    sample = next(iter(ds))
    assert sample["image"].shape == (3, 28, 28) and sample["target"].shape == (4, 28, 28)


def test_normalisation_roundtrip():
    import numpy as np
    norm = TrainConfig().normalisation()
    maps = {"friction": np.array([[0.3]]), "shore": np.array([[150.0]]), "youngs_modulus": np.array([[2e11]]),
            "density": np.array([[7850.0]])}
    back = denormalise_maps(torch.from_numpy(normalise_maps(maps, norm)).double(), norm)
    for k, v in maps.items():
        assert float(back[k]) == pytest.approx(float(v[0, 0]), rel=1e-5)


def test_tiny_trains_below_constant_baseline(tmp_path):
    shards = write_synthetic_shards(tmp_path / "data", train=96, validation=16, size=48, seed=1)
    cfg = TrainConfig(crop=42, lr=2e-3, epochs=8, num_workers=0, progress=False)
    rec = train(shards, tmp_path / "run", model_config=CONFIGS["tiny"], train_config=cfg)
    print({k: round(v, 4) for k, v in rec.items() if "nmae" in k or "alde" in k or "ade" in k})
    assert rec["val_nmae"] < 0.7 * rec["baseline_nmae"], rec
    lines = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 8 and (tmp_path / "run" / "curves.png").stat().st_size > 1000
    model, config, norm = load_model(tmp_path / "run", "cpu")
    assert config["model"]["name"] == "tiny" and norm["hardness"]["hi"] == 200.0
    with torch.no_grad():
        assert model(torch.rand(1, 3, 42, 42))["maps"].shape == (1, 4, 42, 42)


def test_killed_run_resumes_from_checkpoint(small_shards, tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "physlabel.cli.main", "train", str(small_shards), "--out", str(run),
           "--backbone", "tiny", "--crop", "28", "--lr", "1e-3", "--num-workers", "0", "--no-progress"]
    proc = subprocess.Popen([*cmd, "--epochs", "50"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 60
        while not (run / "checkpoints" / "latest").exists():
            assert proc.poll() is None and time.time() < deadline, "training ended before a checkpoint"
            time.sleep(0.2)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    done = json.loads(next((run / "checkpoints").glob("epoch-*/state.json")).read_text())["epoch"]
    with pytest.raises(UserError, match="--resume"):
        train(small_shards, run, model_config=CONFIGS["tiny"], train_config=TrainConfig(crop=28))
    subprocess.run([*cmd, "--resume", "--epochs", str(done + 1)], check=True, env={**os.environ})
    records = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in records][-1] == done + 1
    assert records[-1]["step"] > records[done - 1]["step"]           # continued, not restarted
    assert (run / "checkpoints" / (f"epoch-{done + 1:04d}")).is_dir()


def test_feature_cache_reuses_backbone_output(small_shards, tmp_path):
    cfg = TrainConfig(crop=28, epochs=2, num_workers=0, progress=False, cache_features=True, lr=1e-3)
    lines = []
    rec = train(small_shards, tmp_path / "run", model_config=CONFIGS["tiny"].replace(backbone_train="frozen"),
                train_config=cfg, report=lines.append)
    assert any("feature cache" in ln and "GiB" in ln for ln in lines)
    first = json.loads((tmp_path / "run" / "metrics.jsonl").read_text().splitlines()[0])
    assert first["cache_misses"] > 0
    assert rec["cache_misses"] == first["cache_misses"]               # epoch 2: all hits
    with pytest.raises(UserError, match="frozen"):
        train(small_shards, tmp_path / "run2", model_config=CONFIGS["tiny"], train_config=cfg)
