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
from physlabel.training.checkpoint import checkpoint_dir, load_model
from physlabel.training.config import TrainConfig
from physlabel.training.data import ShardStream, make_loader, view_sets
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
    lines = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 8 and (tmp_path / "run" / "curves.png").stat().st_size > 1000
    # Judged: the checkpoint the product ships (`best`, lowest validation loss; what predict
    # loads), clearly below predicting the training mean everywhere. Not the last epoch: with
    # BatchNorm statistics from batches of four 42 px crops, validation swings from one epoch
    # to the next (0.63 -> 1.30 -> 0.63 -> 1.16 of the baseline over epochs 5-8 with
    # AVX-512 kernels, 0.64 -> 0.74 with AVX2 ones), so the last epoch's figure depends on
    # the CPU's rounding. With the DPT head computing what upstream's does (relu skip,
    # coordinate embedding) the best epoch lands at 0.63 (AVX-512) and 0.65 (AVX2) of the baseline.
    best_epoch = json.loads((checkpoint_dir(tmp_path / "run", "best") / "state.json").read_text())["epoch"]
    best = [r for r in map(json.loads, lines) if r["epoch"] == best_epoch][0]
    print({k: round(v, 4) for k, v in best.items() if "nmae" in k or "alde" in k or "ade" in k})
    assert best["val_nmae"] < 0.75 * best["baseline_nmae"], best
    model, config, norm = load_model(tmp_path / "run", "cpu")
    assert config["model"]["name"] == "tiny" and norm["hardness"]["hi"] == 200.0
    with torch.no_grad():
        assert model(torch.rand(1, 3, 42, 42))["maps"].shape == (1, 4, 42, 42)


def test_killed_run_resumes_from_checkpoint(small_shards, tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "physlabel.cli.main", "train", str(small_shards), "--out", str(run),
           "--backbone", "tiny", "--crop", "28", "--lr", "1e-3", "--num-workers", "0", "-q"]
    proc = subprocess.Popen([*cmd, "--epochs", "50"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        # Wait for the event (the first checkpoint), however long a loaded machine takes; the
        # run itself is finite, so this ends either way.
        while not (run / "checkpoints" / "latest").exists():
            assert proc.poll() is None, "training ended before a checkpoint"
            time.sleep(0.2)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    done = json.loads((checkpoint_dir(run, "latest") / "state.json").read_text())["epoch"]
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


def test_view_sets_are_fixed_per_object_and_seed():
    views = [f"v{i}" for i in range(7)]
    sets = view_sets("obj1", views, 3, seed=5)
    assert sets == view_sets("obj1", list(reversed(views)), 3, seed=5)   # not the order read
    assert all(len(s) == 3 for s in sets) and len(sets) == 3
    assert set(sum(sets, [])) == set(views)                            # every view used; last set topped up
    assert view_sets("obj1", views, 3, seed=6) != sets or view_sets("obj2", views, 3, seed=5) != sets
    assert view_sets("o", ["a"], 2, seed=0) == [["a", "a"]]             # too few views: repeated


def test_several_views_per_sample_train_with_a_bounded_cache(tmp_path):
    data = write_synthetic_shards(tmp_path / "data", train=6, validation=2, size=32, seed=2, views=3)
    mcfg = CONFIGS["tiny"].replace(backbone_train="frozen")
    cfg = TrainConfig(crop=28, epochs=2, batch_size=2, num_workers=0, progress=False, cache_features=True,
                      views_per_sample=2, lr=1e-3)
    rec = train(data, tmp_path / "causal", model_config=mcfg, train_config=cfg)
    first, second = [json.loads(x) for x in (tmp_path / "causal" / "metrics.jsonl").read_text().splitlines()]
    # 6 objects x 2 sets of 2 views; validation is single-view (2 objects x 3 views).
    assert first["cache_misses"] == 6 * 2 + 6 and second["cache_hits"] - first["cache_hits"] == 6 * 2 + 6
    entries = list((tmp_path / "causal" / "feature_cache").rglob("*.safetensors"))
    assert len(entries) == 6 * 2 + 6                                    # epochs reuse the same view sets
    assert first["train_images_per_s"] > 0 and rec["val_nmae"] > 0
    full = train(data, tmp_path / "full", model_config=mcfg.replace(global_attention="full"),
                 train_config=cfg.replace(epochs=1, cache_features=False, views_per_sample=3))
    assert full["step"] == 3                                             # 6 objects, one set of 3 each, batch 2


@pytest.mark.parametrize("option, value", [
    ("--epochs", "-1"), ("--epochs", "0"), ("--batch-size", "0"), ("--lr", "-1"), ("--lr", "0"),
    ("--weight-decay", "-0.1"), ("--grad-clip", "-1"), ("--seed", "-3"), ("--crop", "30"), ("--crop", "0"),
    ("--coupling-layers", "0"), ("--unet-width", "0"), ("--lambda-rank", "-1"), ("--rank-pairs", "0"),
    ("--lambda-mass", "-1"), ("--property-weights", "1,2"), ("--property-weights", "0,0,0,0"),
    ("--num-workers", "-1"), ("--max-train-batches", "-1"), ("--views-per-sample", "0"),
    ("--warm-start-lr-mult", "-1"),
])
def test_train_refuses_out_of_range_numbers(cli_run, tmp_path, option, value):
    result = cli_run("train", tmp_path, "--out", tmp_path / "run", "--backbone", "tiny", option, value, ok=False)
    assert result.exit_code == 2 and option.lstrip("-") in result.output
    assert "Traceback" not in result.output and not (tmp_path / "run").exists()


def test_train_config_checks_its_own_ranges():
    with pytest.raises(UserError, match="epochs must be >= 1, got -1"):
        TrainConfig(epochs=-1)
    with pytest.raises(UserError, match="lr must be > 0"):
        TrainConfig().replace(lr=0.0)
    with pytest.raises(UserError, match="multiple of the 14"):
        TrainConfig(crop=30)


def _copy_shards(src: Path, dest: Path, edit_validation) -> Path:
    """The shards of `src` in `dest`, the validation file rewritten by edit_validation(table)."""
    import pyarrow.parquet as pq

    dest.mkdir(parents=True)
    for f in src.glob("*.parquet"):
        table = pq.read_table(f)
        pq.write_table(edit_validation(table) if f.name.startswith("validation") else table, dest / f.name)
    return dest


def test_a_shard_without_a_needed_column_is_one_line_naming_it(small_shards, tmp_path):
    data = _copy_shards(small_shards, tmp_path / "data", lambda t: t.drop_columns(["image"]))
    cfg = TrainConfig(crop=28, epochs=1, num_workers=0, progress=False)
    with pytest.raises(UserError, match=r"validation-.*has no column image"):
        train(data, tmp_path / "run", model_config=CONFIGS["tiny"], train_config=cfg)


def test_an_empty_validation_split_is_not_reported_as_a_perfect_score(small_shards, tmp_path):
    data = _copy_shards(small_shards, tmp_path / "data", lambda t: t.slice(0, 0))
    lines: list[str] = []
    cfg = TrainConfig(crop=28, epochs=1, num_workers=0, progress=False, lr=1e-3)
    last = train(data, tmp_path / "run", model_config=CONFIGS["tiny"], train_config=cfg, report=lines.append)
    assert "val_nmae" not in last and "val_loss" not in last and last["val_pixels"] == 0  # it was 0.0000
    assert any("not validated" in line for line in lines)
    assert checkpoint_dir(tmp_path / "run", "best") is not None  # chosen by train loss
