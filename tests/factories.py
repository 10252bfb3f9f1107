"""Small source trees for the tests, built from scratch (no downloads, no reference files)."""
from __future__ import annotations

import gzip
import json
import signal
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np

H = W = 48
K = [[50.0, 0.0, 24.0], [0.0, 50.0, 24.0], [0.0, 0.0, 1.0]]


def part_map(view: int) -> np.ndarray:
    """Two parts (ids 1 and 2) on a background; the split line moves with the view."""
    parts = np.zeros((H, W), np.uint16)
    parts[8:40, 8:40] = 1
    parts[8:40, 24 + view % 3:40] = 2
    return parts


def view_rgba(parts: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    colours = {0: (230, 230, 230), 1: (150, 100, 50), 2: (120, 120, 130)}
    rgb = np.zeros((H, W, 3), np.uint8)
    for pid, c in colours.items():
        rgb[parts == pid] = c
    rgb = np.clip(rgb.astype(int) + rng.integers(-5, 6, rgb.shape), 0, 255).astype(np.uint8)
    alpha = np.where(parts > 0, 255, 0).astype(np.uint8)
    return np.dstack([rgb, alpha])


def write_png(path: Path, array: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if array.ndim == 3 and array.shape[2] == 4:
        array = cv2.cvtColor(array, cv2.COLOR_RGBA2BGRA)
    elif array.ndim == 3:
        array = cv2.cvtColor(array, cv2.COLOR_RGB2BGR)
    assert cv2.imwrite(str(path), array)


def pose(view: int) -> list[list[float]]:
    angle = view * 0.5
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    P = np.eye(4)
    P[:3, :3] = R
    P[:3, 3] = -R[:, 2] * 2.0
    return P.tolist()


GT_PARTS = {"1": {"material": "wood", "shore_scale": "D", "shore": 60.0, "name": "body"},
            "2": {"material": "rubber", "shore_scale": "A", "shore": 50.0, "name": "grip"}}


def folder_object(src: Path, object_id: str, views: int = 3, *, depth: bool = True, gt: bool = True,
                  cameras: bool = True, meta: dict | None = None) -> Path:
    root = src / object_id
    cams = {}
    for v in range(views):
        name = f"{v:03d}"
        parts = part_map(v)
        write_png(root / f"{name}.png", view_rgba(parts, v))
        if depth:
            root.joinpath("depth").mkdir(parents=True, exist_ok=True)
            np.save(root / "depth" / f"{name}.npy", np.where(parts > 0, 2.0, 0.0).astype(np.float32))
        if gt:
            write_png(root / "gt" / "parts" / f"{name}.png", parts)
        cams[name] = {"K": K, "c2w": pose(v), "width": W, "height": H}
    if cameras:
        (root / "cameras.json").write_text(json.dumps({"views": cams}))
    if gt:
        (root / "gt" / "parts.json").write_text(json.dumps({"parts": GT_PARTS}))
    (root / "meta.json").write_text(json.dumps(meta if meta is not None else {"mass_kg": 1.5}))
    return root


def abo_object(src: Path, item_id: str, views: int = 2, weight=None) -> Path:
    root = src / item_id
    cams = []
    for v in range(views):
        parts = part_map(v)
        rgb = view_rgba(parts, v)[:, :, :3]
        write_png(root / "render" / "0" / f"render_{v}.jpg", rgb)
        write_png(root / "segmentation" / "0" / f"segmentation_{v}.jpg", np.where(parts > 0, 255, 0).astype(np.uint8))
        abo_pose = np.asarray(pose(v))
        abo_pose[:3, 1:3] *= -1  # ABO's axes: the ingest flips them back
        cams.append({"K": sum(K, []), "pose": abo_pose.ravel().tolist()})
    (root / "metadata.json").write_text(json.dumps({"views": cams}))
    listings = src / "listings" / "metadata"
    listings.mkdir(parents=True, exist_ok=True)
    record = {"item_id": item_id, "domain_name": "amazon.com",
              "item_name": [{"language_tag": "en_US", "value": "Test chair"}],
              "item_weight": weight if weight is not None else
              [{"normalized_value": {"unit": "pounds", "value": 2.5}, "unit": "pounds", "value": 2.5}]}
    with gzip.open(listings / "listings_0.json.gz", "at", encoding="utf-8") as f:
        f.write(json.dumps(record) + "\n")
    return root


def abo500_scene(src: Path, scene: str, views: int = 2, split: str = "train", mass: float = 3.2) -> Path:
    root = src / "scenes" / scene
    frames = []
    for v in range(views):
        parts = part_map(v)
        write_png(root / "images" / f"frame_{v:05d}.png", view_rgba(parts, v))
        gl = np.asarray(pose(v))
        gl[:3, 1:3] *= -1
        frames.append({"file_path": f"images/frame_{v:05d}.png", "transform_matrix": gl.tolist()})
    (root / "transforms.json").write_text(json.dumps({"fl_x": 50.0, "fl_y": 50.0, "cx": 24.0, "cy": 24.0,
                                                      "w": W, "h": H, "frames": frames}))
    splits_path = src / "splits.json"
    splits = json.loads(splits_path.read_text()) if splits_path.exists() else {"train": [], "val": [], "test": []}
    splits[split].append(scene)
    splits_path.write_text(json.dumps(splits))
    weights_path = src / "filtered_product_weights.json"
    weights = json.loads(weights_path.read_text()) if weights_path.exists() else {}
    weights[scene.split("_")[0]] = mass
    weights_path.write_text(json.dumps(weights))
    return root


def ingested(tmp_path: Path, n: int = 2, views: int = 2):
    """A workspace at tmp_path/ws of `n` folder objects obj00.. ingested from tmp_path/src."""
    from physlabel.ingest import ingest
    from physlabel.workspace import Workspace

    for i in range(n):
        folder_object(tmp_path / "src", f"obj{i:02d}", views=views)
    ingest(tmp_path / "src", tmp_path / "ws", progress=False)
    return Workspace.open(tmp_path / "ws")


def segment_record(ws, object_id: str) -> None:
    """segment.json with the ground-truth part maps copied as the segmentation."""
    from physlabel.fsutil import atomic_write_bytes

    views = {}
    for view in ws.object_record(object_id)["views"]:
        data = ws.object_file(object_id, view["gt_parts"]).read_bytes()
        rel = f"segment/{view['name']}.parts.png"
        atomic_write_bytes(ws.object_dir(object_id) / rel, data)
        views[view["name"]] = {"status": "ok", "parts": rel}
    ws.write_record("segment", object_id, {"upstream": ws.record_fingerprint("ingest", object_id), "views": views})


def label_records(ws, object_id: str, materials: dict[int, str | None], *, shore=(40, 60, "D")):
    """segment_record() plus query.json with one accepted answer per part; a part mapped
    to None gets a low-confidence answer."""
    segment_record(ws, object_id)
    answers = []
    for view in ws.object_record(object_id)["views"]:
        for pid, material in materials.items():
            answers.append({"view": view["name"], "part": pid, "material": material or "plastic",
                            "shore_min": shore[0], "shore_max": shore[1], "shore_scale": shore[2],
                            "confidence": 0.9 if material else 0.2,
                            "status": "accepted" if material else "low_confidence"})
    ws.write_record("query", object_id, {"upstream": ws.record_fingerprint("segment", object_id), "answers": answers})


def kill_when(cmd: list[str], files: Path, pattern: str, count: int) -> bool:
    """Run `cmd` and SIGKILL it once `count` files match `pattern` under `files`; True when it
    was killed (False: it finished first). No wall-clock deadline: a loaded machine only
    takes longer."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    while proc.poll() is None:
        if files.is_dir() and len(list(files.glob(pattern))) >= count:
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.002)
    proc.wait()
    return proc.returncode == -signal.SIGKILL


# A material-table entry of one's own (a cork measured in a lab), for table tests.
CORK_ENTRY = """
[materials.cork]
e_from = "shore"
density = { typ = 200, min = 120, max = 240, source = "my lab measurement" }
youngs_modulus = { typ = 2e7, min = 1e7, max = 5e7, source = "my lab measurement" }
poisson = { typ = 0.1, min = 0.0, max = 0.2, source = "my lab measurement" }
friction = { typ = 0.6, min = 0.5, max = 0.7, source = "my lab measurement" }
shore = { scale = "A", typ = 60, min = 40, max = 80, source = "my lab measurement" }
"""


def tiny_run(tmp: Path, *, train_images: int = 8, validation_images: int = 4) -> Path:
    """A tiny PhysVGGT trained one epoch on synthetic shards: tmp/run."""
    from physlabel.model.physvggt import CONFIGS
    from physlabel.training.config import TrainConfig
    from physlabel.training.loop import train
    from physlabel.training.synthetic import write_synthetic_shards

    data = write_synthetic_shards(tmp / "data", train=train_images, validation=validation_images, size=42, seed=0)
    train(data, tmp / "run", model_config=CONFIGS["tiny"],
          train_config=TrainConfig(epochs=1, crop=42, num_workers=0, batch_size=4, progress=False),
          report=lambda _: None)
    return tmp / "run"
