"""`physlabel segment WS`: part masks of every view (docs/segment.md)."""
from __future__ import annotations

import click

from physlabel.cli.executor_options import executor_kwargs, executor_options
from physlabel.cli.common import FiniteFloatRange, device_option, finish, force_option, quiet_option, workers_option


@click.command("segment")
@click.argument("ws", type=click.Path(file_okay=False))
@click.option("--backend", type=click.Choice(["sam2", "classical"]), default=None,
              help="Segmenter; default: sam2 when --model is given, else classical (weight-free).")
@click.option("--model", default=None, metavar="PATH_OR_HUB_ID",
              help="SAM2 weights: a local folder or a hub id already in the local Hugging Face cache "
                   "(never downloaded).")
@click.option("--points-per-side", type=click.IntRange(1), default=32, show_default=True, help="sam2: point grid per side.")
@click.option("--points-per-batch", type=click.IntRange(1), default=64, show_default=True, help="sam2: prompts per forward pass.")
@click.option("--iou-thresh", type=FiniteFloatRange(0, 1), default=0.88, show_default=True, help="sam2: predicted-IoU threshold.")
@click.option("--stability-thresh", type=FiniteFloatRange(0, 1), default=0.95, show_default=True, help="sam2: stability-score threshold.")
@device_option(help="sam2: torch device (auto = cuda when present).")
@click.option("--superpixels", type=click.IntRange(4), default=800, show_default=True, help="classical: watershed seeds per view.")
@click.option("--merge-threshold", type=FiniteFloatRange(0), default=None,
              help="classical: merge cost (about a Lab distance) where merging stops; higher = fewer parts "
                   "[18 with depth, 12 without].")
@click.option("--no-depth", is_flag=True, help="classical: ignore depth maps.")
@click.option("--min-part-area", type=FiniteFloatRange(0, 1), default=None,
              help="Parts smaller than this fraction of the foreground are absorbed by neighbours "
                   "[0.001 for classical, 0.004 for sam2].")
@click.option("--strip-width", type=FiniteFloatRange(0, 1), default=None,
              help="Parts under 2 % of the foreground, at most this fraction of the view's longer side wide "
                   "on average and lying mostly against other parts (blended pixels along an edge) join a "
                   "neighbour; 0 = off [0.008 for classical, 0 for sam2].")
@click.option("--max-parts", type=click.IntRange(1, 65535), default=32, show_default=True, help="Cap on parts per view.")
@click.option("--preview", is_flag=True, help="Also write objects/<id>/segment/preview.png (parts coloured and numbered).")
@force_option
@workers_option
@executor_options
@quiet_option
def segment(ws, backend, model, points_per_side, points_per_batch, iou_thresh, stability_thresh, device,
            superpixels, merge_threshold, no_depth, min_part_area, strip_width, max_parts, preview, force, workers,
            executor, ray_address, cpus_per_worker, gpus_per_worker, quiet):
    """Write non-overlapping part maps of every view to WS/objects/<id>/segment/.

    Foreground from the view's mask (alpha or mask file), else estimated from the light
    backdrop; parts from SAM2 automatic masks or the classical superpixel-merging
    segmenter; shared clean-up (no overlaps, fragments, slivers and strips absorbed, holes
    filled, at most --max-parts). Bad views are recorded with their reason.
    """
    from physlabel.segment.classical import ClassicalConfig
    from physlabel.segment.postprocess import PostConfig
    from physlabel.segment.sam2 import Sam2Config
    from physlabel.segment.stage import SegmentConfig, segment as segment_ws
    from physlabel.workspace import Workspace

    cfg = SegmentConfig(
        backend=backend,
        classical=ClassicalConfig(superpixels=superpixels, **({} if merge_threshold is None else
                                  {"threshold": merge_threshold, "no_depth_threshold": merge_threshold})),
        sam2=Sam2Config(model=model, points_per_side=points_per_side, points_per_batch=points_per_batch,
                        pred_iou_thresh=iou_thresh, stability_score_thresh=stability_thresh, device=device),
        post=PostConfig(min_part_area=min_part_area, strip_width=strip_width, max_parts=max_parts),
        use_depth=not no_depth, preview=preview)
    workspace = Workspace.open(ws)
    report = segment_ws(workspace, cfg, force=force, workers=workers, progress=not quiet,
                        **executor_kwargs(executor, ray_address, cpus_per_worker, gpus_per_worker))
    summary = workspace.read_report("segment") or {}
    if summary.get("views_without_part_masks"):
        objects = summary.get("objects_with_views_without_part_masks", [])
        click.echo(f"segment: {summary['views_without_part_masks']} views where SAM2 found no part masks "
                   f"(kept as one part; flagged no_part_masks in segment.json) in {len(objects)} objects: "
                   f"{', '.join(objects[:5])}{' ...' if len(objects) > 5 else ''}")
    finish(report)
