import base64
import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from PIL import Image

import factories as f

from physlabel.model.physvggt import CONFIGS
from physlabel.predict import Predictor, model_input, output_names, pad_to_square, predict_images
from physlabel.training.config import TrainConfig
from physlabel.training.loop import train
from physlabel.training.synthetic import write_synthetic_shards


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return f.tiny_run(tmp_path_factory.mktemp("run"))


def test_pad_to_square_keeps_the_image():
    rgb = np.zeros((30, 50, 3), np.uint8)
    rgb[5:25, 10:40] = 200
    square, (top, left, h, w) = pad_to_square(rgb)
    assert square.shape == (50, 50, 3) and (h, w) == (30, 50)
    assert (square[top:top + h, left:left + w] == rgb).all()


def _object_on_light(h, w, box, seed=0):
    """A textured dark object on a light, uniform backdrop (no alpha): the estimator finds it."""
    rng = np.random.default_rng(seed)
    rgb = np.full((h, w, 3), 235, np.uint8)
    y0, y1, x0, x1 = box
    rgb[y0:y1, x0:x1] = rng.integers(40, 120, (y1 - y0, x1 - x0, 3), dtype=np.uint8)
    return rgb


def _write(path, rgb):
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR) if rgb.shape[2] == 3 else
                cv2.cvtColor(rgb, cv2.COLOR_RGBA2BGRA))


def test_predict_any_size_and_bad_files(run, tmp_path):
    rng = np.random.default_rng(0)
    _write(tmp_path / "wide.png", _object_on_light(60, 140, (10, 50, 30, 110)))
    rgba = np.dstack([rng.integers(0, 255, (90, 70, 3), dtype=np.uint8), np.zeros((90, 70), np.uint8)])
    rgba[20:70, 10:60, 3] = 255
    _write(tmp_path / "alpha.png", rgba)
    _write(tmp_path / "blank.png", np.full((50, 50, 3), 240, np.uint8))
    (tmp_path / "broken.png").write_bytes(b"\x89PNG not really")
    frames = [Image.fromarray(_object_on_light(60, 60, (10, 50, 10, 50), seed)) for seed in (0, 1)]
    frames[0].save(tmp_path / "anim.webp", save_all=True, append_images=frames[1:])  # no one image to take
    names = ("wide.png", "alpha.png", "broken.png", "blank.png", "anim.webp")
    results = predict_images([tmp_path / n for n in names], run, tmp_path / "out", device="cpu", progress=False)
    assert [r["image"].split("/")[-1] for r in results] == list(names)
    by_name = {r["image"].split("/")[-1]: r for r in results}
    assert "error" in by_name["broken.png"]
    assert "holds 2 frames" in by_name["anim.webp"]["error"]
    assert "foreground estimate is empty" in by_name["blank.png"]["error"]  # never the whole image
    assert not (tmp_path / "out" / "blank").exists()
    for name, shape in (("wide.png", (60, 140)), ("alpha.png", (90, 70))):
        r = by_name[name]
        maps = np.load(tmp_path / "out" / name[:-4] / "maps.npz")
        for key in ("friction", "shore", "youngs_modulus", "density", "grip_force"):
            assert maps[key].shape == shape
        assert (tmp_path / "out" / name[:-4] / "panel.png").is_file()
        assert r["mass_kg"] > 0 and r["units"]["grip_force"] == "N" and r["preprocess"]["mode"] == "crop"
    assert by_name["wide.png"]["foreground"] == "estimated" and by_name["alpha.png"]["foreground"] == "alpha"
    alpha = np.load(tmp_path / "out" / "alpha" / "maps.npz")
    # alpha is the foreground; the 70-wide centre crop of the 90-high image covers rows 10..80
    assert alpha["mask"].sum() == 50 * 50 and np.isnan(alpha["friction"][0, 0])
    assert by_name["alpha.png"]["preprocess"]["box"] == [0, 10, 70, 80]
    inside = alpha["mask"]
    mass = by_name["alpha.png"]["mass_kg"]
    force = alpha["grip_force"][inside]
    assert np.allclose(force, mass * 9.81 / (2 * alpha["friction"][inside]), rtol=1e-4)
    best = by_name["alpha.png"]["grasp"]
    if best["best_region"] is not None:
        assert best["min_grip_force_n"] == min(x["grip_force_n"] for x in by_name["alpha.png"]["regions"])


def test_crop_is_what_training_sees_and_pad_covers_everything(run):
    from physlabel.training.data import preprocess
    from physlabel.training.normalise import denormalise_maps

    predictor = Predictor(run, device="cpu")
    side = predictor.side
    rgb = _object_on_light(50, 90, (5, 45, 10, 80), seed=3)
    h, w = rgb.shape[:2]
    labels = {k: np.ones((h, w), np.float32) for k in ("friction", "shore", "youngs_modulus", "density")}
    sample = preprocess({"image": rgb, "mask": np.ones((h, w), bool), **labels}, crop=side,
                        norm=predictor.norm, mass_kg=None)
    x, geometry = model_input(rgb, side, "crop")
    assert torch.equal(torch.from_numpy(x.transpose(2, 0, 1).copy()).float().div_(255.0), sample["image"])
    assert geometry["box"] == [20, 0, 70, 50]
    # The predicted maps inside the crop are the model's output on the training input, resized back.
    with torch.inference_mode():
        out = predictor.model(sample["image"][None])
    expected = denormalise_maps(out["maps"].float(), predictor.norm)["friction"][0].numpy()
    expected = cv2.resize(expected, (50, 50), interpolation=cv2.INTER_LINEAR)
    fg = np.ones((h, w), bool)
    crop = predictor.predict([rgb], [fg])[0]
    assert np.allclose(crop.maps["friction"][:, 20:70], expected, rtol=1e-5)
    assert np.isnan(crop.maps["friction"][:, :20]).all() and np.isnan(crop.maps["friction"][:, 70:]).all()
    assert crop.mask.sum() == 50 * 50 and crop.mass_raw_kg == pytest.approx(float(torch.exp(out["log_mass"][0])), rel=1e-5)
    pad = Predictor(run, device="cpu", preprocess="pad").predict([rgb], [fg])[0]
    assert np.isfinite(pad.maps["friction"]).all() and pad.mask.all()
    assert pad.preprocess["mode"] == "pad" and "NaN" in crop.preprocess["outside"]


def test_training_ranges_are_stored_and_flag_predictions(run, tmp_path):
    from physlabel.shards import decode_row, iter_rows, shard_files

    state = json.loads(next((run / "checkpoints").glob("epoch-*/state.json")).read_text())
    ranges = state["train_ranges"]
    # the ranges are those of the training split's labels, found here independently
    lo, hi = {}, {}
    for row in iter_rows(shard_files(run.parent / "data", "train")):
        maps = decode_row(row, with_image=False)
        for k in ("friction", "density"):
            v = maps[k][maps["valid"]]
            lo[k], hi[k] = min(lo.get(k, np.inf), v.min()), max(hi.get(k, -np.inf), v.max())
        lo["mass"], hi["mass"] = min(lo.get("mass", np.inf), row["mass_kg"]), max(hi.get("mass", -np.inf), row["mass_kg"])
    for k in ("friction", "density"):
        assert ranges[k] == pytest.approx([lo[k], hi[k]], rel=1e-6)
    assert ranges["mass_kg"] == pytest.approx([lo["mass"], hi["mass"]])

    rgb = _object_on_light(40, 40, (8, 32, 8, 32), seed=5)
    fg = np.zeros((40, 40), bool)
    fg[8:32, 8:32] = True
    first = Predictor(run, device="cpu").predict([rgb], [fg])[0]
    # A copy of the run whose training split had far heavier objects and higher friction
    # than anything predicted here: the mass is clamped up and flagged, friction flagged.
    other = tmp_path / "run"
    shutil.copytree(run, other)
    for path in (other / "checkpoints").glob("epoch-*/state.json"):
        st = json.loads(path.read_text())
        st["train_ranges"]["mass_kg"] = [first.mass_raw_kg * 10, first.mass_raw_kg * 20]
        st["train_ranges"]["friction"] = [float(np.nanmax(first.maps["friction"])) + 0.05, 1.0]
        path.write_text(json.dumps(st))
    cv2.imwrite(str(tmp_path / "img.png"), cv2.cvtColor(np.dstack([rgb, fg * 255]).astype(np.uint8), cv2.COLOR_RGBA2BGRA))
    r = predict_images([tmp_path / "img.png"], other, tmp_path / "out", device="cpu", progress=False)[0]
    assert r["mass_kg"] == pytest.approx(first.mass_raw_kg * 10, rel=1e-5)
    assert r["mass_raw_kg"] == pytest.approx(first.mass_raw_kg, rel=1e-5)
    assert r["out_of_range"]["mass"]["clamped"] and r["out_of_range"]["maps"]["friction"]["share"] == 1.0
    assert r["out_of_range"]["maps"]["density"]["share"] == 0.0
    assert any(w.startswith("mass") and "clamped" in w for w in r["warnings"])
    assert any(w.startswith("friction: 100.0%") for w in r["warnings"])
    maps = np.load(tmp_path / "out" / "img" / "maps.npz")
    assert np.allclose(maps["grip_force"][fg], r["mass_kg"] * 9.81 / (2 * maps["friction"][fg]), rtol=1e-4)
    # the panel says it in red below the heatmaps; the unflagged run's panel has no such line
    flagged = cv2.imread(str(tmp_path / "out" / "img" / "panel.png"))
    plain_r = predict_images([tmp_path / "img.png"], run, tmp_path / "plain", device="cpu", progress=False)[0]
    plain = cv2.imread(str(tmp_path / "plain" / "img" / "panel.png"))
    assert plain_r["warnings"] == [] and flagged.shape[0] > plain.shape[0]
    red = (flagged[plain.shape[0]:, :, 2] > 150) & (flagged[plain.shape[0]:, :, 1] < 60)
    assert red.any()


def test_same_named_inputs_get_their_own_folders(run, tmp_path, cli_run):
    for folder, seed in (("a", 1), ("b", 2)):
        (tmp_path / folder).mkdir()
        _write(tmp_path / folder / "000.png", _object_on_light(40, 40, (8, 32, 8, 32), seed=seed))
    out = cli_run("predict", tmp_path / "a" / "000.png", tmp_path / "b" / "000.png", "--checkpoint", run,
                  "--out", tmp_path / "out", "--json", "-q").output
    results = json.loads(out)
    assert [Path(r["out"]).name for r in results] == ["a-000", "b-000"]
    for r in results:
        summary = json.loads((Path(r["out"]) / "summary.json").read_text())
        assert summary["image"] == r["image"]
    a, b = (np.load(Path(r["out"]) / "maps.npz")["friction"] for r in results)
    assert not np.array_equal(a, b, equal_nan=True)  # two predictions, not one written twice
    assert output_names([Path("x.png"), Path("x.jpg"), Path("x.png")]) == ["x-png", "x-jpg", "x-png-2"]
    assert output_names([Path("p/q/000.png"), Path("r/q/000.png"), Path("s/000.png")]) == ["p-q-000", "r-q-000", "s-000"]


def test_predict_exit_status_when_an_input_fails(run, tmp_path, cli_run):
    _write(tmp_path / "good.png", _object_on_light(40, 40, (8, 32, 8, 32)))
    (tmp_path / "notes.png").write_text("not an image")
    result = cli_run("predict", tmp_path / "good.png", tmp_path / "notes.png", tmp_path / "missing.png",
                     "--checkpoint", run, "--out", tmp_path / "out", "-q", ok=False)
    assert result.exit_code == 1
    assert "notes.png: error:" in result.output and "missing.png: error:" in result.output
    assert "2 of 3 inputs failed" in result.output
    assert (tmp_path / "out" / "good" / "summary.json").is_file()
    ok = cli_run("predict", tmp_path / "good.png", "--checkpoint", run, "--out", tmp_path / "out2", "-q")
    assert ok.exit_code == 0


@pytest.mark.parametrize("damage,needle", [
    ("weights", "model.safetensors cannot be read"),
    ("config", "holds a JSON list, not a training run's settings"),
    ("config-without-model", "has no model settings"),
    ("state", "state.json cannot be read"),
])
def test_a_damaged_checkpoint_is_one_line_naming_the_file(run, tmp_path, cli_run, damage, needle):
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    if damage == "weights":
        weights = next(copy.glob("checkpoints/*/model.safetensors"))
        weights.write_bytes(weights.read_bytes()[:100])  # cut off
    elif damage == "config":
        (copy / "config.json").write_text("[1, 2]")
    elif damage == "config-without-model":
        config = json.loads((copy / "config.json").read_text())
        del config["model"]
        (copy / "config.json").write_text(json.dumps(config))
    else:
        for state in copy.glob("checkpoints/*/state.json"):
            state.write_text("{bad")
    _write(tmp_path / "good.png", _object_on_light(48, 48, (8, 40, 8, 40)))
    result = cli_run("predict", tmp_path / "good.png", "--checkpoint", copy, "--out", tmp_path / "out", "-q", ok=False)
    assert result.exit_code == 2 and needle in result.output and "Traceback" not in result.output


class _RunsCode:
    def __reduce__(self):
        return (os.system, ("echo pwned > pwned.txt",))


def test_a_weights_file_holding_code_is_refused_in_one_line_and_never_run(tmp_path, monkeypatch):
    from physlabel.errors import UserError

    monkeypatch.chdir(tmp_path)
    evil = tmp_path / "evil.pt"
    torch.save({"model": _RunsCode()}, evil)
    from physlabel.model.physvggt import PhysVGGT
    from physlabel.training.checkpoint import load_backbone_weights

    with pytest.raises(UserError, match="evil.pt cannot be loaded as plain tensors"):  # train --weights, predict's fallback
        load_backbone_weights(PhysVGGT(config=CONFIGS["tiny"]), evil)
    assert not (tmp_path / "pwned.txt").exists()


def test_eval_and_points(run, tmp_path, cli_run):
    data = run.parent / "data"
    out = json.loads(cli_run("eval", data, "--checkpoint", run, "--split", "validation", "--json", "-q").output)
    dense = out["dense"]
    assert dense["views"] == 4 and dense["pixels"]["friction"]["n"] > 0 and dense["failed"] == []
    assert 0 < dense["pixels"]["friction"]["MnRE"] <= 1 and dense["preprocess"]["mode"] == "crop"
    assert out["mass_table"]["this_model"]["MnRE"] == dense["mass"]["MnRE"] and not out["mass_table"]["abo500_test"]
    text = cli_run("eval", data, "--checkpoint", run, "--split", "validation", "-q").output
    assert "| NeRF2Physics | 12.73 | 0.736 | 0.564 | per-scene NeRF + VLM |" in text
    assert "| PhysVGGT (report) | 4.73 | 0.574 | 0.655 | feed-forward |" in text
    m = dense["mass"]
    assert f"| {m['ADE']:.2f} | {m['ALDE']:.3f} | {m['MnRE']:.3f} | feed-forward |" in text
    assert "NOT the ABO-500 test split" in text
    rng = np.random.default_rng(1)
    cv2.imwrite(str(tmp_path / "real.png"), rng.integers(0, 255, (40, 40, 3), dtype=np.uint8))
    (tmp_path / "points.csv").write_text("image,x,y,property,value,scale\nreal.png,10,10,friction,0.5,\n"
                                         "real.png,20,20,shore,40,D\nreal.png,99,99,shore,40,D\n")
    result = cli_run("eval", data, "--checkpoint", run, "--split", "validation", "--json", "-q",
                     "--points", tmp_path / "points.csv", ok=False)
    assert result.exit_code == 1 and "line 4: (99, 99) lies outside the 40x40 image" in result.output
    pts = json.loads(result.stdout)["points"]
    assert pts["friction"]["n"] == 1 and pts["shore"]["n"] == 1 and len(pts["skipped"]) == 1
    predictor = Predictor(run, device="cpu")
    pred = predictor.predict([cv2.cvtColor(cv2.imread(str(tmp_path / "real.png")), cv2.COLOR_BGR2RGB)],
                             [np.ones((40, 40), bool)])[0]
    assert pts["shore"]["ADE"] == pytest.approx(abs(pred.maps["shore"][20, 20] - 140.0), rel=1e-5)
    bad = cli_run("eval", data, "--checkpoint", tmp_path / "nope", ok=False)
    assert bad.exit_code == 2 and "does not exist" in bad.output


def test_demo_end_to_end(tmp_path, cli_run):
    result = cli_run("demo", tmp_path / "demo", "--objects", "4", "--views", "2", "--size", "64", "--epochs", "1",
                     "--crop", "28", "-q")
    report = tmp_path / "demo" / "report.html"
    assert f"report: {report.resolve()}" in result.output
    html = report.read_text()
    for needle in ("raw part-material accuracy", "refined part-material accuracy", "Training", "Metrics on the",
                   "Predictions on held-out views", "data:image/png;base64"):
        assert needle in html, needle
    summary = json.loads((tmp_path / "demo" / "report.json").read_text())
    assert summary["score"]["materials"]["raw"]["parts"] > 0 and summary["eval"]["views"] > 0
    # every prediction the report names is shown from its own folder (views share the name 000.png)
    shown = summary["predictions"]
    assert len(shown) >= 2 and all("error" not in p for p in shown)
    assert len({p["out"] for p in shown}) == len({p["image"] for p in shown}) == len(shown)
    for p in shown:
        assert json.loads((Path(p["out"]) / "summary.json").read_text())["image"] == p["image"]
        panel = base64.b64encode((Path(p["out"]) / "panel.png").read_bytes()).decode()
        assert html.count(panel) == 1


def test_a_rerun_demo_trains_the_model_its_report_describes(tmp_path, cli_run):
    args = ("demo", tmp_path / "demo", "--objects", "4", "--views", "2", "--size", "64", "--crop", "28", "-q")
    cli_run(*args, "--epochs", "1")
    cli_run(*args, "--epochs", "2")  # more epochs, same settings: resumed, not reused as it was
    run = tmp_path / "demo" / "run"
    from physlabel.training.checkpoint import checkpoint_dir

    state = json.loads((checkpoint_dir(run) / "state.json").read_text())
    assert state["epoch"] == 2 and [h["epoch"] for h in state["history"]] == [1, 2]
    assert json.loads((tmp_path / "demo" / "report.json").read_text())["config"]["epochs"] == 2
    cli_run(*args, "--epochs", "1", "--lr", "0.01")  # other settings: trained anew
    stored = json.loads((run / "config.json").read_text())["train"]
    assert stored["lr"] == 0.01 and stored["epochs"] == 1 and not (run / "checkpoints" / "epoch-0002").exists()


def test_a_diverging_training_stops_and_a_broken_checkpoint_predicts_nothing(run, tmp_path):
    from safetensors.torch import load_file, save_file

    from physlabel.errors import UserError
    from physlabel.training.checkpoint import checkpoint_dir

    data = write_synthetic_shards(tmp_path / "data", train=8, validation=4, size=42, seed=0)
    with pytest.raises(UserError, match="training diverged: the loss is"):
        train(data, tmp_path / "diverged", model_config=CONFIGS["tiny"],
              train_config=TrainConfig(epochs=2, crop=42, num_workers=0, batch_size=4, progress=False, lr=1e30),
              report=lambda _: None)
    broken = tmp_path / "broken"
    shutil.copytree(run, broken)
    weights = checkpoint_dir(broken) / "model.safetensors"
    state = load_file(str(weights))
    state = {k: torch.full_like(v, float("nan")) if v.is_floating_point() else v for k, v in state.items()}
    save_file(state, str(weights))
    _write(tmp_path / "good.png", _object_on_light(48, 48, (8, 40, 8, 40)))
    results = predict_images([tmp_path / "good.png"], broken, tmp_path / "out", device="cpu", progress=False)
    assert "are not finite numbers (NaN or inf): the checkpoint is broken" in results[0]["error"]
    assert not (tmp_path / "out" / "good").exists()


def test_demo_with_no_held_out_object_stops_before_any_work(tmp_path, cli_run):
    """--objects 2 (seed 0) puts both objects in the train split: the demo ran every step
    and then failed at eval; it now says so at once, with a count that works."""
    from physlabel.synth.corpus import split_of

    assert {split_of(0, 0), split_of(0, 1)} == {"train"}
    result = cli_run("demo", tmp_path / "demo", "--objects", "2", "-q", ok=False)
    assert result.exit_code == 2 and "nothing is held out" in result.output and "--objects 3" in result.output
    assert not (tmp_path / "demo").exists()
    assert split_of(0, 2) != "train"  # the suggested count does hold one out
