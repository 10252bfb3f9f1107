"""`physlabel demo OUT`: the whole system on a fresh machine with nothing downloaded.

synth -> ingest -> segment (classical) -> query (mock, with noise) -> refine -> rasterize
-> train (tiny) -> eval -> predict on held-out views, then OUT/report.html: example parts
and their labels, raw vs refined accuracy, training curves, the metrics table and
prediction panels. The VLM is the mock backend (no weights can be downloaded here), so
the labels measure the pipeline, not a real model; the report says so.
"""
from __future__ import annotations

import base64
import html
import itertools
import json
import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from physlabel.errors import UserError
from physlabel.fsutil import atomic_write_text

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DemoConfig:
    objects: int = 24
    views: int = 8
    size: int = 256
    seed: int = 0
    noise: float = 0.3
    epochs: int = 6
    crop: int = 112
    lr: float = 2e-3
    batch_size: int = 8
    predict_views: int = 4


def _check_held_out(cfg: DemoConfig) -> None:
    """The demo evaluates on held-out objects: refuse, before any work, a corpus whose
    objects all fall in the train split (it failed at eval, after every other step)."""
    from physlabel.synth.corpus import split_of

    if any(split_of(cfg.seed, i) != "train" for i in range(cfg.objects)):
        return
    enough = next(n for n in range(cfg.objects + 1, cfg.objects + 100) if split_of(cfg.seed, n - 1) != "train")
    raise UserError(f"with --seed {cfg.seed} all {cfg.objects} objects fall in the train split, so nothing is "
                    f"held out to evaluate; use --objects {enough} or more")


def run_demo(out: str | Path, cfg: DemoConfig = DemoConfig(), *, echo: Callable[[str], None] = log.info,
             progress: bool = True) -> Path:
    from physlabel.evaluate import evaluate_shards, markdown_table
    from physlabel.ingest import ingest
    from physlabel.model.physvggt import CONFIGS
    from physlabel.predict import Predictor, predict_images
    from physlabel.query.stage import QueryStage
    from physlabel.refine.stage import RefineStage
    from physlabel.score import score
    from physlabel.segment.stage import SegmentConfig, SegmentStage
    from physlabel.stages.rasterize import rasterize
    from physlabel.stages.runner import run_stage
    from physlabel.synth import synthesize
    from physlabel.training.config import TrainConfig
    from physlabel.training.loop import train
    from physlabel.workspace import Workspace

    _check_held_out(cfg)
    out = Path(out)
    src, ws_path, run, pred_dir = out / "synth", out / "ws", out / "run", out / "predictions"
    timings: dict[str, float] = {}

    def step(name: str, fn: Callable[[], Any]) -> Any:
        echo(f"demo: {name} ...")
        t0 = time.perf_counter()
        result = fn()
        timings[name] = time.perf_counter() - t0
        return result

    step("synth", lambda: synthesize(src, objects=cfg.objects, views=cfg.views, size=cfg.size, seed=cfg.seed,
                                     progress=progress))
    step("ingest", lambda: ingest(src, ws_path, progress=progress))
    ws = Workspace.open(ws_path)
    step("segment", lambda: run_stage(ws, SegmentStage(SegmentConfig(preview=True)), progress=progress))
    step("query", lambda: run_stage(ws, QueryStage(backend="mock", backend_options={"noise": cfg.noise, "seed": cfg.seed,
                                                   "table": ws.materials}, save_panels=True), progress=progress))
    step("refine", lambda: run_stage(ws, RefineStage(backend="mock", backend_options={"seed": cfg.seed, "table": ws.materials},
                                                     preview=True), progress=progress))
    step("rasterize", lambda: rasterize(ws, progress=progress))
    scores = score(ws)
    train_views = sum(len(ws.object_record(o)["views"]) for o in ws.object_ids()
                      if ws.object_record(o)["split"] == "train")
    tcfg = TrainConfig(epochs=cfg.epochs, crop=cfg.crop, lr=cfg.lr, batch_size=max(2, min(cfg.batch_size, train_views)),
                       num_workers=0, progress=progress)
    done, resume = _earlier_run(run, tcfg)
    if not done:
        step("train", lambda: train(ws_path, run, model_config=CONFIGS["tiny"], train_config=tcfg, report=echo,
                                    resume=resume))
    predictor = Predictor(run, device="cpu")
    split = "test" if any((ws_path / "shards" / "data").glob("test-*.parquet")) else "validation"
    metrics = step("eval", lambda: evaluate_shards(predictor, ws_path, split, progress=progress))
    held_out = [o for o in ws.object_ids() if ws.object_record(o)["split"] == split]
    # first views of the held-out objects, then their second views, ... (a few objects still fill the page)
    by_object = [[ws.object_file(o, v["image"]) for v in ws.object_record(o)["views"]] for o in held_out]
    images = [v for turn in itertools.zip_longest(*by_object) for v in turn if v is not None][: cfg.predict_views]
    predictions = step("predict", lambda: predict_images(images, run, pred_dir, device="cpu", progress=progress))
    report = out / "report.html"
    atomic_write_text(report, _html(ws, run, scores, metrics, markdown_table({"dense": metrics}), predictions,
                                    timings, cfg))
    shown = [{k: p[k] for k in ("image", "out", "error", "mass_kg", "warnings") if k in p} for p in predictions]
    atomic_write_text(out / "report.json", json.dumps({"config": vars(cfg), "seconds": timings, "score": scores,
                                                       "eval": metrics, "predictions": shown}, indent=2, default=str))
    echo(f"demo: total {sum(timings.values()):.0f} s")
    return report


def _earlier_run(run: Path, tcfg: Any) -> tuple[bool, bool]:
    """(finished, resume) for the training run a rerun finds: finished with these settings
    (reused), killed before its last epoch (resumed), or made with other settings (removed:
    the report must describe the model it shows)."""
    from physlabel.training.checkpoint import checkpoint_dir, read_run_config, read_state_json

    ck = checkpoint_dir(run)
    if ck is None:
        shutil.rmtree(run, ignore_errors=True)  # nothing finished in it
        return False, False
    try:
        stored = read_run_config(run)["train"]
        epoch = read_state_json(ck)["epoch"]
    except (UserError, ValueError, KeyError, TypeError, OSError):
        stored, epoch = None, 0
    wanted = vars(tcfg)
    same = stored is not None and all(stored.get(k) == wanted[k] for k in ("crop", "lr", "batch_size"))
    if same and epoch >= tcfg.epochs and stored.get("epochs") == tcfg.epochs:
        return True, False
    if same and epoch < tcfg.epochs:
        return False, True
    shutil.rmtree(run)  # other settings, or fewer epochs than it has
    return False, False


def _img(path: Path, width: int | None = None) -> str:
    if not path.is_file():
        return ""
    mime = "image/png" if path.suffix == ".png" else "image/jpeg"
    data = base64.b64encode(path.read_bytes()).decode()
    style = f' style="max-width:{width}px"' if width else ""
    return f'<img src="data:{mime};base64,{data}"{style} alt="{html.escape(path.name)}">'


def _md_to_html(table: str) -> str:
    rows = [r.strip().strip("|").split("|") for r in table.strip().splitlines() if not r.startswith("|---")]
    head, body = rows[0], rows[1:]
    th = "".join(f"<th>{html.escape(c.strip())}</th>" for c in head)
    trs = "".join("<tr>" + "".join(f"<td>{html.escape(c.strip())}</td>" for c in r) + "</tr>" for r in body)
    return f"<table><tr>{th}</tr>{trs}</table>"


def _fmt(v: Any) -> str:
    return "-" if v is None else f"{v:.3f}" if isinstance(v, float) else html.escape(str(v))


def _html(ws, run: Path, scores: dict, metrics: dict, table: str, predictions: list, timings: dict, cfg: DemoConfig) -> str:
    parts = []
    mat = scores.get("materials") or {}
    seg = scores.get("segmentation") or {}
    corr = scores.get("correspondence") or {}
    parts.append("<h1>physlabel demo</h1>")
    parts.append(f"<p>{cfg.objects} synthetic objects x {cfg.views} views at {cfg.size} px (seed {cfg.seed}). "
                 f"The vision-language model is the <b>mock backend</b> answering from ground truth with "
                 f"{cfg.noise:.0%} plausible wrong materials, so these figures measure the pipeline, not a model.</p>")
    parts.append("<h2>Time per step</h2><table><tr><th>step</th><th>seconds</th></tr>" +
                 "".join(f"<tr><td>{k}</td><td>{v:.1f}</td></tr>" for k, v in timings.items()) +
                 f"<tr><td><b>total</b></td><td><b>{sum(timings.values()):.1f}</b></td></tr></table>")
    parts.append("<h2>Pseudo-labels against ground truth</h2><table><tr><th>measure</th><th>value</th></tr>")
    rows = [("segmentation: mean best-match IoU", seg.get("mean_best_iou")),
            ("raw part-material accuracy (query)", (mat.get("raw") or {}).get("accuracy")),
            ("<b>vote-only part-material accuracy (refine, no oracle)</b>", (mat.get("vote") or {}).get("accuracy")),
            ("refined part-material accuracy (refine; the mock composite reads ground truth)",
             (mat.get("refined") or {}).get("accuracy")),
            ("correspondence pair precision", corr.get("pair_precision")),
            ("correspondence pair recall", corr.get("pair_recall")),
            ("correspondence pair precision by material (pairs whose parts share a material)",
             corr.get("material_pair_precision"))]
    parts.append("".join(f"<tr><td>{k}</td><td>{_fmt(v)}</td></tr>" for k, v in rows) + "</table>")
    maps = (scores.get("maps") or {}).get("properties") or {}
    if maps:
        parts.append("<p>Rasterized maps vs ground-truth maps (pixels):</p><table><tr><th>property</th><th>ADE</th>"
                     "<th>ALDE</th><th>APE</th><th>MnRE</th></tr>" +
                     "".join(f"<tr><td>{k}</td><td>{_fmt(m['ADE'])}</td><td>{_fmt(m['ALDE'])}</td><td>{_fmt(m['APE'])}</td>"
                             f"<td>{_fmt(m['MnRE'])}</td></tr>" for k, m in maps.items()) + "</table>")
    parts.append("<h2>Examples: parts and labels</h2>")
    for object_id in ws.object_ids()[:3]:
        d = ws.object_dir(object_id)
        panels = sorted((d / "query").glob("*.jpg"))[:2]
        parts.append(f"<h3>{html.escape(object_id)}</h3><p>segmentation</p>{_img(d / 'segment' / 'preview.png', 900)}"
                     f"<p>query images (whole | part | close-up)</p>{''.join(_img(p, 440) for p in panels)}"
                     f"<p>final materials (* = set by refinement: vote or correction)</p>{_img(d / 'refine' / 'result.png', 900)}")
    parts.append(f"<h2>Training (tiny backbone)</h2>{_img(run / 'curves.png', 900)}")
    parts.append(f"<h2>Metrics on the {html.escape(metrics['split'])} split</h2>{_md_to_html(table)}"
                 f"<p>{html.escape(metrics['aggregation']['pixels'])}; objects: {html.escape(metrics['aggregation']['objects_mean'])}.</p>")
    parts.append("<h2>Predictions on held-out views</h2>")
    for p in predictions:  # each in its own output folder (predict.output_names), so each panel is its own
        name = html.escape(f"{Path(p['image']).parent.parent.name}, view {Path(p['image']).stem}")
        if "error" in p:
            parts.append(f"<p>{name}: not predicted ({html.escape(p['error'])})</p>")
            continue
        flags = "".join(f"<br><span style='color:#c00'>{html.escape(w)}</span>" for w in p["warnings"])
        parts.append(f"<p>{name}: mass {p['mass_kg']:.3g} kg, best contact {_fmt(p['grasp']['min_grip_force_n'])} N"
                     f"{flags}</p>{_img(Path(p['out']) / 'panel.png', 1400)}")
    style = ("body{font-family:sans-serif;max-width:1450px;margin:auto;padding:1em}table{border-collapse:collapse}"
             "td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}img{display:block;margin:4px 0}")
    return f"<!doctype html><html><head><meta charset='utf-8'><title>physlabel demo</title><style>{style}</style></head><body>{''.join(parts)}</body></html>"
