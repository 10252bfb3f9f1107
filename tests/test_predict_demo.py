import json

import cv2
import numpy as np
import pytest

from physlabel.model.physvggt import CONFIGS
from physlabel.predict import Predictor, pad_to_square, predict_images
from physlabel.training.config import TrainConfig
from physlabel.training.loop import train
from physlabel.training.synthetic import write_synthetic_shards


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("run")
    data = write_synthetic_shards(tmp / "data", train=8, validation=4, size=42, seed=0)
    out = tmp / "run"
    train(data, out, model_config=CONFIGS["tiny"], train_config=TrainConfig(epochs=1, crop=42, num_workers=0,
                                                                         batch_size=4, progress=False),
          report=lambda _: None)
    return out


def test_pad_to_square_keeps_the_image():
    rgb = np.zeros((30, 50, 3), np.uint8)
    rgb[5:25, 10:40] = 200
    square, (top, left, h, w) = pad_to_square(rgb)
    assert square.shape == (50, 50, 3) and (h, w) == (30, 50)
    assert (square[top:top + h, left:left + w] == rgb).all()


def test_predict_any_size_and_bad_files(run, tmp_path):
    rng = np.random.default_rng(0)
    wide = rng.integers(0, 255, (60, 140, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "wide.png"), wide)
    rgba = np.dstack([rng.integers(0, 255, (90, 70, 3), dtype=np.uint8), np.zeros((90, 70), np.uint8)])
    rgba[20:70, 10:60, 3] = 255
    cv2.imwrite(str(tmp_path / "alpha.png"), rgba)
    (tmp_path / "broken.png").write_bytes(b"\x89PNG not really")
    results = predict_images([tmp_path / "wide.png", tmp_path / "alpha.png", tmp_path / "broken.png"], run,
                             tmp_path / "out", device="cpu", progress=False)
    by_name = {r["image"].split("/")[-1]: r for r in results}
    assert "error" in by_name["broken.png"]
    for name, shape in (("wide.png", (60, 140)), ("alpha.png", (90, 70))):
        r = by_name[name]
        maps = np.load(tmp_path / "out" / name[:-4] / "maps.npz")
        for key in ("friction", "shore", "youngs_modulus", "density", "grip_force"):
            assert maps[key].shape == shape
        assert (tmp_path / "out" / name[:-4] / "panel.png").is_file()
        assert r["mass_kg"] > 0 and r["units"]["grip_force"] == "N"
    alpha = np.load(tmp_path / "out" / "alpha" / "maps.npz")
    assert alpha["mask"].sum() == 50 * 50 and np.isnan(alpha["friction"][0, 0])  # alpha is the foreground
    inside = alpha["mask"]
    mass = by_name["alpha.png"]["mass_kg"]
    force = alpha["grip_force"][inside]
    assert np.allclose(force, mass * 9.81 / (2 * alpha["friction"][inside]), rtol=1e-4)
    best = by_name["alpha.png"]["grasp"]
    if best["best_region"] is not None:
        assert best["min_grip_force_n"] == min(x["grip_force_n"] for x in by_name["alpha.png"]["regions"])


def test_eval_and_points(run, tmp_path, cli_run):
    data = run.parent / "data"
    out = json.loads(cli_run("eval", data, "--checkpoint", run, "--split", "validation", "--json", "-q").output)
    dense = out["dense"]
    assert dense["views"] == 4 and dense["pixels"]["friction"]["n"] > 0
    assert 0 < dense["pixels"]["friction"]["MnRE"] <= 1
    rng = np.random.default_rng(1)
    cv2.imwrite(str(tmp_path / "real.png"), rng.integers(0, 255, (40, 40, 3), dtype=np.uint8))
    (tmp_path / "points.csv").write_text("image,x,y,property,value,scale\nreal.png,10,10,friction,0.5,\n"
                                         "real.png,20,20,shore,40,D\nreal.png,99,99,shore,40,D\n")
    out = json.loads(cli_run("eval", data, "--checkpoint", run, "--split", "validation", "--json", "-q",
                             "--points", tmp_path / "points.csv").output)
    pts = out["points"]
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
