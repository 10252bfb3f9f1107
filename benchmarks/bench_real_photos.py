"""Real photos nobody here made: scikit-image's coffee cup and motorcycle, through ingest and
segment without any mask, and the overlay sheet of docs/segment.md (the cup as shipped).

    .venv/bin/pip install -e '.[photos]'      # scikit-image: this script and the docs only
    .venv/bin/python benchmarks/bench_real_photos.py [--sheet docs/segment_real_photos.jpg]

The coffee cup is a JPEG without alpha, mask or depth (the colour-only foreground), and the
same photo as scikit-image ships it (PNG, `coffee_as_shipped`, no JPEG round trip), and
nine variants of it (coffee_variants: other JPEG qualities, crops, a mirror image, a smaller
size, blur, noise), whose spread of part counts is printed. The
motorcycle is the left image of scikit-image's stereo pair; its shipped disparity d becomes
a depth map 1000 / d (scale does not matter), so it runs as an RGB-D view; its foreground
without depth is shown beside. Each is segmented with the classical defaults and with
--merge-threshold 40; printed: foreground share of the image and parts per view.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw


def coffee_variants(rgb: np.ndarray) -> dict[str, np.ndarray]:
    """The coffee cup as other cameras and pipelines could have delivered it: other JPEG
    qualities, a crop, a mirror image, a smaller size, a slight blur, sensor noise. A part
    count that holds on one encoding only is luck; these show its spread."""
    import cv2

    def jpeg(quality: int) -> np.ndarray:
        ok, buf = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
        return cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1]

    noise = np.random.default_rng(0).normal(0, 2, rgb.shape)
    return {"jpeg90": jpeg(90), "jpeg85": jpeg(85), "jpeg100": jpeg(100),
            "crop": rgb[4:, 4:], "crop_right": rgb[:, :-8], "mirror": rgb[:, ::-1],
            "scaled_0.9": cv2.resize(rgb, None, fx=0.9, fy=0.9, interpolation=cv2.INTER_AREA),
            "blur_0.7": cv2.GaussianBlur(rgb, (0, 0), 0.7),
            "noise_2": np.clip(np.rint(rgb + noise), 0, 255).astype(np.uint8)}


def write_sources(src: Path) -> list[str]:
    """The photos as objects of a folder layout; returns the coffee variants' object names."""
    import skimage.data

    (src / "coffee").mkdir(parents=True)
    Image.fromarray(skimage.data.coffee()).save(src / "coffee" / "000.jpg", quality=95)
    (src / "coffee_as_shipped").mkdir()  # the same photo without the JPEG round trip
    Image.fromarray(skimage.data.coffee()).save(src / "coffee_as_shipped" / "000.png")
    variants = []
    for name, rgb in coffee_variants(skimage.data.coffee()).items():  # PNG: no further loss
        (src / f"coffee_{name}").mkdir()
        Image.fromarray(np.ascontiguousarray(rgb)).save(src / f"coffee_{name}" / "000.png")
        variants.append(f"coffee_{name}")
    left, _, disparity = skimage.data.stereo_motorcycle()
    (src / "motorcycle" / "depth").mkdir(parents=True)
    Image.fromarray(left).save(src / "motorcycle" / "000.png")
    ok = np.isfinite(disparity) & (disparity > 0)
    np.save(src / "motorcycle" / "depth" / "000.npy",
            np.where(ok, 1000.0 / np.where(ok, disparity, 1), 0).astype(np.float32))
    return variants


def _tile(img: np.ndarray, text: str, width: int = 360) -> np.ndarray:
    im = Image.fromarray(img).resize((width, round(width * img.shape[0] / img.shape[1])))
    canvas = Image.new("RGB", (width, 260), (255, 255, 255))
    canvas.paste(im, (0, 16))
    ImageDraw.Draw(canvas).text((4, 2), text, fill=(0, 0, 0))
    return np.asarray(canvas)


def _dim(rgb: np.ndarray, fg: np.ndarray) -> np.ndarray:
    out = rgb.copy()
    out[~fg] = (out[~fg] * 0.25).astype(np.uint8)
    return out


def _view_entry(ws: Path, name: str) -> dict:
    """The segment record's entry of the photo's one view; a view segment failed on stops
    the benchmark with its reason."""
    entry = json.loads((ws / "objects" / name / "segment.json").read_text())["views"]["000"]
    if entry.get("status") != "ok":
        raise SystemExit(f"{name}: segment failed on its view: {entry.get('reason', 'no reason given')}")
    return entry


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sheet", default=None, help="write the overlay sheet here (JPEG)")
    a = ap.parse_args()
    from physlabel.imageio import read_label_png
    from physlabel.segment.foreground import estimate_foreground
    from physlabel.segment.preview import overlay

    cli = [sys.executable, "-m", "physlabel.cli.main"]
    settings = {"defaults": [], "--merge-threshold 40": ["--merge-threshold", "40"]}
    with tempfile.TemporaryDirectory(prefix="bench_real_") as tmp:
        src = Path(tmp) / "src"
        variants = write_sources(src)
        parts_of = {}
        for label, extra in settings.items():
            ws = Path(tmp) / label.replace(" ", "_")
            subprocess.run(cli + ["ingest", str(src), str(ws), "-q"], check=True, stdout=subprocess.DEVNULL)
            subprocess.run(cli + ["segment", str(ws), "-q", *extra], check=True, stdout=subprocess.DEVNULL)
            for name in ("coffee", "coffee_as_shipped", "motorcycle"):
                entry = _view_entry(ws, name)
                fg = read_label_png(ws / "objects" / name / entry["foreground"]) > 0
                parts = read_label_png(ws / "objects" / name / entry["parts"])
                parts_of[(name, label)] = (fg, parts)
                print(f"{name}, {label}: foreground {entry['foreground_source']} ({fg.mean():.3f} of the image), "
                      f"{int(parts.max())} parts")
            counts = sorted(int(read_label_png(ws / "objects" / v / _view_entry(ws, v)["parts"]).max())
                            for v in variants)
            within = sum(c <= 8 for c in counts)
            print(f"coffee, {label}, {len(counts)} variants ({', '.join(v.removeprefix('coffee_') for v in variants)}): "
                  f"parts {counts[0]}-{counts[-1]}, median {counts[len(counts) // 2]}, {within} of {len(counts)} at most 8")
        if a.sheet:
            rows = []
            for name, image in (("coffee_as_shipped", "coffee_as_shipped/000.png"), ("motorcycle", "motorcycle/000.png")):
                rgb = np.asarray(Image.open(src / image).convert("RGB"))
                fg = parts_of[(name, "defaults")][0]
                how = "colour only (GrabCut)" if name.startswith("coffee") else "depth from the shipped disparity"
                row = [_tile(_dim(rgb, fg), f"{name}: estimated foreground, {how}")]
                if name == "motorcycle":
                    row.append(_tile(_dim(rgb, estimate_foreground(rgb)), "motorcycle: foreground without depth (GrabCut)"))
                for label in settings:
                    parts = parts_of[(name, label)][1]
                    row.append(_tile(overlay(rgb, parts), f"{name}: classical {label}, {int(parts.max())} parts"))
                while len(row) < 4:
                    row.append(np.full_like(row[0], 255))
                rows.append(np.concatenate(row, 1))
            Image.fromarray(np.concatenate(rows, 0)).save(a.sheet, quality=85)
            print(f"sheet: {a.sheet}")


if __name__ == "__main__":
    main()
