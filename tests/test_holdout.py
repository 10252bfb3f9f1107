"""The ABO-500 test objects stay out of training and validation (physlabel.holdout)."""
import json

import pytest

import factories as f
from physlabel.errors import UserError
from physlabel.holdout import items_in_shards
from physlabel.ingest import ingest
from physlabel.model.physvggt import CONFIGS
from physlabel.shards import shard_files
from physlabel.stages.rasterize import RasterizeConfig, rasterize
from physlabel.training.config import TrainConfig
from physlabel.training.loop import train
from physlabel.workspace import Workspace

TINY = TrainConfig(epochs=1, crop=28, num_workers=0, batch_size=2, progress=False, max_train_batches=1)


def _abo500_splits(root, test_scenes):
    root.mkdir(parents=True, exist_ok=True)
    (root / "splits.json").write_text(json.dumps({"train": ["B0OTHER_ATVPDKIKX0DER"], "val": [], "test": test_scenes}))
    return root


def test_abo500_source_holds_its_test_scenes_out(tmp_path):
    for scene, split in (("B0AAA_ATVPDKIKX0DER", "train"), ("B0BBB_ATVPDKIKX0DER", "val"),
                         ("B0CCC_ATVPDKIKX0DER", "test")):
        f.abo500_scene(tmp_path / "src", scene, split=split)
    ingest(tmp_path / "src", tmp_path / "ws", progress=False)
    ws = Workspace.open(tmp_path / "ws")
    assert ws.info["holdout"]["items"] == ["B0CCC"]
    assert {o: ws.object_record(o)["split"] for o in ws.object_ids()} == {
        "B0AAA_ATVPDKIKX0DER": "train", "B0BBB_ATVPDKIKX0DER": "validation", "B0CCC_ATVPDKIKX0DER": "test"}


def test_abo_items_of_the_abo500_test_list_go_to_test(tmp_path, cli_run):
    for item in ("B0TEST", "B0KEEP"):
        f.abo_object(tmp_path / "src", item)
    (tmp_path / "src" / "train_test_split.csv").write_text("B0TEST,TRAIN,1,0\nB0KEEP,TRAIN,1,0\n")
    abo500 = _abo500_splits(tmp_path / "abo500", ["B0TEST_ATVPDKIKX0DER"])
    cli_run("ingest", tmp_path / "src", tmp_path / "ws", "--holdout", abo500 / "splits.json", "-q")
    ws = Workspace.open(tmp_path / "ws")
    test, keep = ws.object_record("B0TEST"), ws.object_record("B0KEEP")
    assert (test["split"], test["split_from"], test["split_before_holdout"]) == ("test", "holdout", "train")
    assert keep["split"] == "train"
    bad = cli_run("ingest", tmp_path / "src", tmp_path / "ws2", "--holdout", tmp_path / "src", ok=False)
    assert bad.exit_code == 2 and "no ABO-500 splits.json" in bad.output


def test_training_refuses_shards_holding_test_objects(tmp_path):
    for name in ("B0TEST", "B0KEEP1", "B0KEEP2"):
        f.folder_object(tmp_path / "src", name, views=2, meta={"mass_kg": 1.5, "split": "train"})
    ingest(tmp_path / "src", tmp_path / "ws", progress=False)
    ws = Workspace.open(tmp_path / "ws")
    rasterize(ws, RasterizeConfig(labels="gt"), progress=False)
    assert ws.object_record("B0TEST")["split"] == "train"  # built before the hold-out was known
    abo500 = _abo500_splits(tmp_path / "abo500", ["B0TEST_ATVPDKIKX0DER"])
    # shards without a hold-out list: refused once train is told the list
    with pytest.raises(UserError, match=r"1 ABO-500 test object\(s\).*B0TEST.*--allow-test-objects"):
        train(ws.root, tmp_path / "run0", model_config=CONFIGS["tiny"], train_config=TINY.replace(holdout=str(abo500)))
    train(ws.root, tmp_path / "run1", model_config=CONFIGS["tiny"],
          train_config=TINY.replace(holdout=str(abo500), allow_test_objects=True))
    # ingest with the hold-out moves the object already ingested; the shards then carry the list
    ingest(tmp_path / "src", ws.root, holdout=abo500, progress=False)
    ws = Workspace.open(ws.root)
    assert ws.object_record("B0TEST")["split"] == "test" and ws.info["holdout"]["items"] == ["B0TEST"]
    rasterize(ws, RasterizeConfig(labels="gt"), progress=False)
    files = shard_files(ws.root / "shards" / "data")
    assert items_in_shards(files) == {"B0TEST"} and all(items_in_shards([p]) for p in files)
    train(ws.root, tmp_path / "run2", model_config=CONFIGS["tiny"], train_config=TINY)
    # a record put back into train (by hand, an older tool): the shards' own list refuses it
    record = ws.object_record("B0TEST")
    record["split"] = "train"
    (ws.object_dir("B0TEST") / "object.json").write_text(json.dumps(record))
    rasterize(ws, RasterizeConfig(labels="gt"), progress=False)
    with pytest.raises(UserError, match="B0TEST"):
        train(ws.root, tmp_path / "run3", model_config=CONFIGS["tiny"], train_config=TINY)
