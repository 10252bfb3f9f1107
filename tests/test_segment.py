import json
from dataclasses import replace

import cv2
import numpy as np
import pytest

import factories as f
from physlabel.errors import ItemError, UserError
from physlabel.imageio import read_label_png
from physlabel.ingest import ingest
from physlabel.score import score_segmentation
from physlabel.segment.foreground import estimate_foreground
from physlabel.segment.postprocess import PostConfig, clean_part_map, masks_to_labels
from physlabel.segment.sam2 import Sam2Config
from physlabel.segment.stage import SegmentConfig, SegmentStage, segment
from physlabel.workspace import Workspace


def _workspace(tmp_path, n=2, views=3, **kw):
    for i in range(n):
        f.folder_object(tmp_path / "src", f"obj{i:02d}", views=views, **kw)
    ingest(tmp_path / "src", tmp_path / "ws", progress=False)
    return Workspace.open(tmp_path / "ws")


def _best_ious(gt, pred):
    out = []
    for g in (1, 2):
        m = gt == g
        out.append(max(((pred == p) & m).sum() / ((pred == p) | m).sum() for p in np.unique(pred[m]) if p > 0))
    return out


def test_classical_splits_parts_inside_foreground(tmp_path):
    ws = _workspace(tmp_path)
    report = segment(ws, SegmentConfig(preview=True), progress=False)
    assert report.counts["done"] == 2
    for o in ws.object_ids():
        rec = ws.read_record("segment", o)
        assert rec["backend"] == "classical" and rec["config"]["backend"] == "classical"
        assert (ws.object_dir(o) / "segment" / "preview.png").is_file()
        for v, entry in rec["views"].items():
            assert entry["status"] == "ok"
            parts = read_label_png(ws.object_file(o, entry["parts"]))
            fg = read_label_png(ws.object_file(o, entry["foreground"])) > 0
            gt = f.part_map(int(v))
            assert ((parts > 0) == fg).all()  # every fg pixel in exactly one part, none outside
            assert entry["parts_cover_foreground"] is bool((parts[fg] > 0).all())  # readers skip the fg file on it
            assert (fg == (gt > 0)).all()
            assert min(_best_ious(gt, parts)) > 0.85
            ids = [i["id"] for i in entry["info"]]
            assert ids == list(range(1, parts.max() + 1))
            for i in entry["info"]:
                assert i["area"] == int((parts == i["id"]).sum())
                x0, y0, x1, y1 = i["bbox"]
                assert not ((parts == i["id"]) & ~np.pad(np.ones((y1 - y0, x1 - x0), bool), ((y0, parts.shape[0] - y1), (x0, parts.shape[1] - x1)))).any()
    score = score_segmentation(ws)
    assert score["views"] == 6 and score["mean_best_iou"] > 0.85
    # a rerun skips finished objects
    assert segment(ws, progress=False).counts["skipped"] == 2


def test_postprocess_resolves_overlaps_and_fragments():
    fg = np.zeros((60, 60), bool)
    fg[5:55, 5:55] = True
    whole = fg.copy()
    half = np.zeros_like(fg)
    half[5:55, 30:55] = True
    speck = np.zeros_like(fg)
    speck[10:12, 10:12] = True
    labels, scores = masks_to_labels([whole, half, speck], [0.9, 0.8, 0.99], fg)
    labels[20:23, 20:23] = 0  # a hole
    parts, info = clean_part_map(labels, fg, PostConfig(min_part_area=0.01, max_parts=8), scores)
    assert set(np.unique(parts)) == {0, 1, 2}
    assert ((parts > 0) == fg).all()
    assert (parts[5:55, 31:55] == parts[30, 40]).all() and parts[10, 10] == parts[20, 20] != parts[30, 40]
    assert [i["area"] for i in info] == sorted([i["area"] for i in info], reverse=True)
    capped, _ = clean_part_map(labels, fg, PostConfig(max_parts=1), scores)
    assert set(np.unique(capped)) == {0, 1}


def test_foreground_estimated_without_alpha(tmp_path):
    parts = np.zeros((96, 96), np.uint16)
    parts[20:76, 24:72] = 1
    parts[20:76, 48:72] = 2
    rgba = cv2.resize(f.view_rgba(np.zeros((48, 48), np.uint16), 0), (96, 96))  # noisy light backdrop
    rgb = rgba[:, :, :3].copy()
    rgb[parts == 1] = (150, 60, 40)
    rgb[parts == 2] = (40, 70, 150)
    src = tmp_path / "src" / "jpg"
    src.mkdir(parents=True)
    cv2.imwrite(str(src / "000.jpg"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
    fg = estimate_foreground(cv2.cvtColor(cv2.imread(str(src / "000.jpg")), cv2.COLOR_BGR2RGB))
    iou = (fg & (parts > 0)).sum() / (fg | (parts > 0)).sum()
    assert iou > 0.95
    ingest(tmp_path / "src", tmp_path / "ws", progress=False)
    ws = Workspace.open(tmp_path / "ws")
    assert ws.object_record("jpg")["views"][0]["mask"] is None
    segment(ws, progress=False)
    entry = ws.read_record("segment", "jpg")["views"]["000"]
    assert entry["status"] == "ok" and entry["foreground_source"] == "estimated"
    pred = read_label_png(ws.object_file("jpg", entry["parts"]))
    assert min(_best_ious(parts, pred)) > 0.85


def test_bad_views_recorded_and_all_bad_fails(tmp_path):
    ws = _workspace(tmp_path, n=2, views=3)
    o = ws.object_ids()[0]
    rec = ws.object_record(o)
    ws.object_file(o, rec["views"][0]["image"]).write_bytes(b"garbage")
    flat = np.full((48, 48, 3), 200, np.uint8)
    ok, buf = cv2.imencode(".png", flat)
    ws.object_file(o, rec["views"][1]["image"]).write_bytes(buf.tobytes())
    segment(ws, progress=False)
    views = ws.read_record("segment", o)["views"]
    assert views["000"]["status"] == "failed" and "unreadable" in views["000"]["reason"]
    assert views["001"]["status"] == "failed" and "single colour" in views["001"]["reason"]
    assert views["002"]["status"] == "ok"
    # empty foreground, and an object whose views all fail
    o2 = ws.object_ids()[1]
    for view in ws.object_record(o2)["views"]:
        cv2.imwrite(str(ws.object_file(o2, view["mask"])), np.zeros((48, 48), np.uint8))
    with pytest.raises(ItemError, match="all 3 views failed: empty foreground"):
        SegmentStage().process(ws, o2)


def test_missing_sam2_model_is_a_user_error(tmp_path):
    ws = _workspace(tmp_path, n=1, views=1)
    with pytest.raises(UserError, match="--model"):
        segment(ws, SegmentConfig(backend="sam2"), progress=False)
    with pytest.raises(UserError, match="local"):
        segment(ws, SegmentConfig(sam2=Sam2Config(model=str(tmp_path / "nope"))), progress=False)
    with pytest.raises(UserError, match="not available locally"):
        segment(ws, SegmentConfig(sam2=Sam2Config(model="nobody/no-such-sam2-model")), progress=False)


def test_sam2_tiny_random_model_end_to_end(tmp_path, monkeypatch):
    transformers = pytest.importorskip("transformers")
    if not hasattr(transformers, "Sam2Model"):
        pytest.skip("transformers has no SAM2")
    pytest.importorskip("torchvision")
    from transformers import Sam2Config as HFConfig, Sam2ImageProcessor, Sam2Model, Sam2Processor
    from transformers.models.sam2.configuration_sam2 import (Sam2HieraDetConfig, Sam2MaskDecoderConfig,
                                                             Sam2PromptEncoderConfig, Sam2VisionConfig)
    import torch

    torch.manual_seed(0)
    backbone = Sam2HieraDetConfig(hidden_size=12, image_size=128, embed_dim_per_stage=[12, 24, 48, 96],
                                  blocks_per_stage=[1, 2, 7, 2], num_attention_heads_per_stage=[1, 1, 1, 1])
    vision = Sam2VisionConfig(backbone_config=backbone, backbone_channel_list=[96, 48, 24, 12],
                              backbone_feature_sizes=[[32, 32], [16, 16], [8, 8]], fpn_hidden_size=32)
    config = HFConfig(vision_config=vision, prompt_encoder_config=Sam2PromptEncoderConfig(hidden_size=32, image_size=128),
                      mask_decoder_config=Sam2MaskDecoderConfig(hidden_size=32))
    model_dir = tmp_path / "tiny-sam2"
    Sam2Model(config).save_pretrained(model_dir)
    Sam2Processor(image_processor=Sam2ImageProcessor(size={"height": 128, "width": 128},
                                                     mask_size={"height": 32, "width": 32})).save_pretrained(model_dir)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    ws = _workspace(tmp_path, n=1, views=2)
    cfg = SegmentConfig(sam2=Sam2Config(model=str(model_dir), points_per_side=4, points_per_batch=16,
                                        pred_iou_thresh=0.0, stability_score_thresh=0.0, device="cpu"))
    report = segment(ws, cfg, progress=False)
    assert report.counts["done"] == 1, report.summary()
    rec = ws.read_record("segment", ws.object_ids()[0])
    assert rec["backend"] == "sam2" and rec["config"]["sam2"]["points_per_side"] == 4
    for entry in rec["views"].values():
        assert entry["status"] == "ok"
        parts = read_label_png(ws.object_file(ws.object_ids()[0], entry["parts"]))
        fg = read_label_png(ws.object_file(ws.object_ids()[0], entry["foreground"])) > 0
        assert ((parts > 0) == fg).all() and parts.max() >= 1 and len(entry["info"]) == parts.max()


def test_sam2_view_without_part_masks_is_flagged(tmp_path, monkeypatch):
    """A view for which SAM2 returns only the whole object (or nothing) is flagged in the
    record and counted in the stage's summary; a view with part masks is not."""
    from physlabel.segment import stage as st
    from physlabel.segment.postprocess import masks_to_labels as to_labels

    ws = _workspace(tmp_path, n=2, views=2)
    cfg = SegmentConfig(sam2=Sam2Config(model="fake-sam2"))
    first = ws.object_ids()[0]

    def fake(rgb, fg, depth=None):
        if fake.object == first:
            return to_labels([fg] if fake.view == "000" else [], [0.9], fg)
        left = fg.copy()
        left[:, fg.shape[1] // 2:] = False
        return to_labels([fg, left], [0.9, 0.8], fg)

    monkeypatch.setitem(st._BACKEND_CACHE, ("sam2", cfg.sam2), fake)
    real = st.segment_view

    def spy(ws_, object_id, view, cfg_, backend, *rest):
        fake.object, fake.view = object_id, view["name"]
        return real(ws_, object_id, view, cfg_, backend, *rest)

    monkeypatch.setattr(st, "segment_view", spy)
    monkeypatch.setattr(st, "model_identity", lambda model: {"model": model})
    segment(ws, cfg, progress=False)
    views = ws.read_record("segment", first)["views"]
    assert all("no part masks" in views[v]["no_part_masks"] for v in ("000", "001"))
    assert not any("no_part_masks" in v for v in ws.read_record("segment", ws.object_ids()[1])["views"].values())
    summary = ws.read_report("segment")
    assert summary["views_without_part_masks"] == 2 and summary["objects_with_views_without_part_masks"] == [first]


def test_cli_segment(tmp_path):
    from click.testing import CliRunner

    from physlabel.cli.segment_cmd import segment as cmd

    ws = _workspace(tmp_path, n=1, views=2)
    result = CliRunner().invoke(cmd, [str(ws.root), "-q", "--max-parts", "4", "--strip-width", "0", "--preview"])
    assert result.exit_code == 0, result.output
    assert "segment: 1 done" in result.output
    rec = json.loads((ws.object_dir(ws.object_ids()[0]) / "segment.json").read_text())
    assert rec["config"]["post"]["max_parts"] == 4 and rec["config"]["post"]["strip_width"] == 0


def _fold_view(concave: bool, size=128):
    """Two same-colour planar faces meeting at a vertical crease in the middle of the view:
    a valley (concave from the camera: the crease is the farthest line) or a ridge."""
    rng = np.random.default_rng(0)
    u = np.arange(size, dtype=np.float32)
    fg = np.zeros((size, size), bool)
    fg[16:112, 16:112] = True
    dist = 48 - np.abs(u - 64)  # 0 at the crease
    z = 2.0 + (0.004 if concave else -0.004) * dist
    depth = np.where(fg, np.broadcast_to(z, (size, size)), 0).astype(np.float32)
    rgb = np.full((size, size, 3), 230, np.uint8)
    rgb[fg] = np.clip(np.array([150, 110, 70]) + rng.normal(0, 6, (int(fg.sum()), 3)), 0, 255).astype(np.uint8)
    K = np.array([[256.0, 0, 63.5], [0, 256.0, 63.5], [0, 0, 1]])
    gt = np.zeros((size, size), np.uint16)
    gt[16:112, 16:64] = 1
    gt[16:112, 64:112] = 2
    return rgb, fg, depth, K, gt


def test_geometry_cues_concave_and_convex_creases():
    from physlabel.segment.geometry import pair_cues

    for concave in (True, False):
        _, fg, depth, K, _ = _fold_view(concave)
        cues = pair_cues(depth, fg, K)
        hor_concave, hor_convex = cues.concave[0], cues.convex[0]
        at_crease, away = slice(62, 65), slice(30, 50)
        strong, other = (hor_concave, hor_convex) if concave else (hor_convex, hor_concave)
        assert strong[20:108, at_crease].max(1).min() > 0.9  # every row sees the crease
        assert other[20:108, 20:108].max() == 0
        assert hor_concave[20:108, away].max() == 0 and hor_convex[20:108, away].max() == 0
        assert cues.cut[20:108, 62:66].any(1).all() and not cues.cut[20:108, away].any()
        assert cues.jump[0][20:108, 17:110].max() == 0  # the faces are smooth: no depth jump inside


def test_classical_splits_same_colour_parts_at_concave_crease():
    from physlabel.segment.classical import segment_classical

    rgb, fg, depth, K, gt = _fold_view(concave=True)
    raw, scores = segment_classical(rgb, fg, depth, K=K)
    parts, _ = clean_part_map(raw, fg, scores=scores)
    assert min(_best_ious(gt, parts)) > 0.85
    # the same faces as a convex ridge (two faces of one box-shaped part) stay one part
    rgb, fg, depth, K, gt = _fold_view(concave=False)
    raw, scores = segment_classical(rgb, fg, depth, K=K)
    parts, _ = clean_part_map(raw, fg, scores=scores)
    assert len(np.unique(parts[fg])) == 1
    # without depth nothing separates the two faces: no split is required, only a valid map
    raw, scores = segment_classical(rgb, fg, None)
    parts, _ = clean_part_map(raw, fg, scores=scores)
    assert ((parts > 0) == fg).all()
    # a depth map without K falls back to an assumed field of view and still sees the crease
    rgb, fg, depth, K, gt = _fold_view(concave=True)
    raw, scores = segment_classical(rgb, fg, depth)
    parts, _ = clean_part_map(raw, fg, scores=scores)
    assert min(_best_ious(gt, parts)) > 0.85


def _legs_scene(leg_colours):
    """A 128 px view: a wide top (one colour) on four separate legs (coloured per leg)."""
    rng = np.random.default_rng(0)
    rgb = np.full((128, 128, 3), 245, np.uint8)
    gt = np.zeros((128, 128), np.int32)
    rgb[10:60, 4:124] = (200, 60, 50)
    gt[10:60, 4:124] = 1
    for k, x in enumerate((10, 42, 80, 112)):  # each leg ~3 % of the object
        rgb[60:116, x:x + 5] = leg_colours[k]
        gt[60:116, x:x + 5] = 2 + k
    rgb = np.clip(rgb.astype(np.int16) + rng.integers(-3, 4, rgb.shape), 0, 255).astype(np.uint8)
    return rgb, gt > 0, gt


def test_classical_groups_repeated_pieces_into_one_part():
    from physlabel.segment.classical import ClassicalConfig, segment_classical

    rgb, fg, gt = _legs_scene([(40, 90, 160)] * 4)  # four legs of one finish: one part
    raw, scores = segment_classical(rgb, fg, None)
    parts, _ = clean_part_map(raw, fg, PostConfig().for_backend("classical"), scores)
    legs = [np.bincount(parts[gt == g]).argmax() for g in (2, 3, 4, 5)]
    assert len(set(legs)) == 1 and legs[0] != np.bincount(parts[gt == 1]).argmax()
    # grouping off: each leg is its own part
    raw, scores = segment_classical(rgb, fg, None, ClassicalConfig(group_colour=0))
    parts, _ = clean_part_map(raw, fg, PostConfig().for_backend("classical"), scores)
    assert len({np.bincount(parts[gt == g]).argmax() for g in (2, 3, 4, 5)}) == 4
    # two legs of one colour, two of another: two groups, never one
    rgb, fg, gt = _legs_scene([(40, 90, 160), (40, 160, 60), (40, 90, 160), (40, 160, 60)])
    raw, scores = segment_classical(rgb, fg, None)
    parts, _ = clean_part_map(raw, fg, PostConfig().for_backend("classical"), scores)
    legs = [np.bincount(parts[gt == g]).argmax() for g in (2, 3, 4, 5)]
    assert legs[0] == legs[2] and legs[1] == legs[3] and legs[0] != legs[1]


def test_classical_groups_only_pieces_at_one_height():
    """A chair of one finish: two back posts above the seat and four legs below it. The
    legs are one part and the posts another (alike pieces at other heights are parts of
    their own); without the row-overlap test all six pieces become one part."""
    from physlabel.segment.classical import ClassicalConfig, segment_classical

    rng = np.random.default_rng(0)
    rgb = np.full((128, 128, 3), 245, np.uint8)
    gt = np.zeros((128, 128), np.int32)
    rgb[50:70, 4:124] = (200, 60, 50)  # the seat
    gt[50:70, 4:124] = 1
    for x in (10, 112):  # posts
        rgb[5:50, x:x + 5] = (40, 90, 160)
        gt[5:50, x:x + 5] = 2
    for x in (10, 42, 80, 112):  # legs
        rgb[70:116, x:x + 5] = (40, 90, 160)
        gt[70:116, x:x + 5] = 3
    rgb = np.clip(rgb.astype(np.int16) + rng.integers(-3, 4, rgb.shape), 0, 255).astype(np.uint8)
    fg = gt > 0
    post = PostConfig().for_backend("classical")
    posts, legs = [(20, 12), (20, 114)], [(100, x + 2) for x in (10, 42, 80, 112)]

    def pieces(cfg):
        raw, scores = segment_classical(rgb, fg, None, cfg)
        parts, _ = clean_part_map(raw, fg, post, scores)
        return {parts[p] for p in posts}, {parts[p] for p in legs}, parts[60, 60]

    p, l, seat = pieces(ClassicalConfig())
    assert len(p) == 1 and len(l) == 1 and p != l and seat not in p | l
    p, l, _ = pieces(ClassicalConfig(group_row_overlap=-1))
    assert len(p | l) == 1


def test_classical_keeps_different_blobs_apart():
    from physlabel.segment.classical import segment_classical

    rgb = np.full((96, 96, 3), 245, np.uint8)
    fg = np.zeros((96, 96), bool)
    rgb[20:40, 10:30] = (200, 60, 50)
    rgb[60:80, 60:80] = (40, 90, 160)
    fg[20:40, 10:30] = fg[60:80, 60:80] = True
    parts, _ = clean_part_map(*segment_classical(rgb, fg, None)[:1], fg, PostConfig().for_backend("classical"))
    assert parts[30, 20] != parts[70, 70] and parts[30, 20] > 0 and parts[70, 70] > 0


def test_post_config_backend_defaults():
    classical = PostConfig().for_backend("classical")
    assert (classical.min_part_area, classical.sliver_width) == (0.001, 0)
    sam2 = PostConfig().for_backend("sam2")
    assert (sam2.min_part_area, sam2.sliver_width) == (0.004, 1)
    assert PostConfig(min_part_area=0.01).for_backend("classical").min_part_area == 0.01  # explicit wins
    assert (classical.strip_width, sam2.strip_width) == (0.008, 0.0)
    rec = SegmentStage(SegmentConfig()).config()
    assert rec["post"]["min_part_area"] == 0.001 and rec["post"]["sliver_width"] == 0 and rec["post"]["strip_width"] == 0.008


def _stripes_view(size=128):
    """Two same-colour parts on one flat plane (a coplanar joint in the middle): the left
    one striped vertically, the right one horizontally, as two wooden boards of one finish
    whose grain runs in different directions."""
    rng = np.random.default_rng(0)
    fg = np.zeros((size, size), bool)
    fg[16:112, 16:112] = True
    yy, xx = np.mgrid[0:size, 0:size]
    stripes = np.where(xx < 64, np.sin(2 * np.pi * xx / 4), np.sin(2 * np.pi * yy / 4))
    shade = 1 + 0.15 * stripes + rng.normal(0, 0.02, (size, size))
    rgb = np.full((size, size, 3), 230, np.uint8)
    rgb[fg] = np.clip(np.array([150, 110, 70]) * shade[fg][:, None], 0, 255).astype(np.uint8)
    depth = np.where(fg, 2.0, 0).astype(np.float32)
    K = np.array([[256.0, 0, 63.5], [0, 256.0, 63.5], [0, 0, 1]])
    gt = np.zeros((size, size), np.uint16)
    gt[16:112, 16:64] = 1
    gt[16:112, 64:112] = 2
    return rgb, fg, depth, K, gt


def test_texture_orientation_splits_same_finish_parts_at_flat_joint():
    from physlabel.segment.classical import ClassicalConfig, segment_classical, texture_orientation

    rgb, fg, depth, K, gt = _stripes_view()
    o = texture_orientation(rgb, 5)
    assert o[40:90, 25:55, 0].mean() > 0.8 and o[40:90, 75:105, 0].mean() < -0.8  # cos 2t: x vs y gradients
    raw, scores = segment_classical(rgb, fg, depth, K=K)
    parts, _ = clean_part_map(raw, fg, PostConfig().for_backend("classical"), scores)
    assert min(_best_ious(gt, parts)) > 0.85
    # without the cue colour, texture strength and geometry see one part
    raw, scores = segment_classical(rgb, fg, depth, ClassicalConfig(orient_weight=0), K=K)
    parts, _ = clean_part_map(raw, fg, PostConfig().for_backend("classical"), scores)
    assert len(np.unique(parts[fg])) == 1


def test_orientation_term_trusts_small_regions_less():
    """A few pixels always look coherent: the orientation cost of a tiny fragment against
    a large region is scaled down (a / (a + orient_area)), that of two large regions is not."""
    from physlabel.segment.classical import ClassicalConfig, _Graph
    cfg = ClassicalConfig()
    g = object.__new__(_Graph)
    g.cfg = cfg
    # area, L, a, b sums, L^2 sum, orientation sums: opposite orientations, same colour
    node = np.array([[0, 0, 0, 0, 0, 0, 0],
                     [5000, 0, 0, 0, 0, 5000, 0],
                     [5000, 0, 0, 0, 0, -5000, 0],
                     [5, 0, 0, 0, 0, -5, 0]], float)
    cost = g._appearance_cost(node, np.array([1, 1]), np.array([2, 3]))
    assert cost[0] > 0.95 * 2 * cfg.orient_weight
    assert cost[1] < 0.1 * 2 * cfg.orient_weight


def _shadowed_scene(base, dark, other):
    """A 128 px flat view: part 1 of colour `base`, its right strip in shadow (base x `dark`),
    and part 2 beside it, a different hue of similar lightness."""
    rng = np.random.default_rng(0)
    rgb = np.full((128, 128, 3), 245, np.uint8)
    gt = np.zeros((128, 128), np.int32)
    rgb[16:112, 8:64] = base
    rgb[16:112, 64:88] = (np.array(base) * dark).astype(np.uint8)
    gt[16:112, 8:88] = 1
    rgb[16:112, 88:120] = other
    gt[16:112, 88:120] = 2
    rgb = np.clip(rgb.astype(np.int16) + rng.integers(-3, 4, rgb.shape), 0, 255).astype(np.uint8)
    depth = np.where(gt > 0, 1.0, 0.0).astype(np.float32)  # one plane: no geometric cue at all
    return rgb, gt > 0, depth, gt


def test_classical_colour_is_shading_normalised():
    """A shadow halving a part's brightness does not split it (plain Lab chroma did: IoU 0.71),
    and a neighbour of another hue stays apart."""
    from physlabel.segment.classical import segment_classical

    for base, other in (((200, 60, 60), (200, 110, 60)), ((60, 140, 60), (60, 120, 120))):
        rgb, fg, depth, gt = _shadowed_scene(base, 0.5, other)
        raw, scores = segment_classical(rgb, fg, depth)
        parts, _ = clean_part_map(raw, fg, PostConfig().for_backend("classical"), scores)
        assert min(_best_ious(gt, parts)) > 0.95, (base, other)


def test_edge_strength_ignores_the_silhouette():
    from physlabel.segment.classical import edge_strength

    lab = np.zeros((64, 64, 3), np.float32)
    lab[...] = (90.0, 0.0, 0.0)  # light backdrop
    fg = np.zeros((64, 64), bool)
    fg[16:48, 16:48] = True
    lab[fg] = (30.0, 40.0, -20.0)
    lab[fg, 0] += np.where(np.arange(64)[None, :] < 32, 0.0, 20.0).repeat(64, 0)[fg]  # one inner step
    edge = edge_strength(lab, fg)
    assert float(edge[17:47, 16].max()) < 1e-3 and float(edge[17:47, 47].max()) < 1e-3  # along the silhouette
    assert float(edge[30, 31:33].min()) > 2.0  # the real step inside the part is kept


def test_small_regions_join_the_neighbour_they_look_like():
    """A fragment left after merging joins its cheapest neighbour (same colour), not the one
    it shares the longest boundary with (postprocess's rule)."""
    from physlabel.segment.classical import ClassicalConfig, _Graph

    labels = np.zeros((20, 20), np.int32)
    labels[:, :10] = 1  # red, large
    labels[:, 12:] = 2  # blue
    labels[8:14, 10:12] = 3  # a 12 px blue fragment: 10 px of boundary with red, 6 with blue
    labels[:8, 10:12] = 1
    labels[14:, 10:12] = 1
    lab = np.zeros((20, 20, 3), np.float32)
    lab[labels == 1] = (10.0, 60.0, 40.0)
    lab[(labels == 2) | (labels == 3)] = (10.0, 10.0, -50.0)
    graph = _Graph(labels, lab, np.zeros((20, 20), np.float32), None, ClassicalConfig())
    rep = graph.merge_all(threshold=-1.0)  # nothing merges on cost
    assert len({rep[1], rep[2], rep[3]}) == 3
    rep = graph.absorb_small(min_pixels=20)
    assert rep[3] == rep[2] != rep[1]


def test_classical_groups_pieces_that_are_large():
    """A stool: four legs of one finish, each ~15 % of the object, are one part (no area
    cap: the row test keeps a shelf's boards apart); the seat stays apart."""
    from physlabel.segment.classical import ClassicalConfig, segment_classical

    rng = np.random.default_rng(0)
    rgb = np.full((128, 128, 3), 245, np.uint8)
    gt = np.zeros((128, 128), np.int32)
    rgb[8:18, 4:124] = (150, 90, 50)
    gt[8:18, 4:124] = 1
    for k, x in enumerate((10, 42, 80, 112)):
        rgb[18:118, x:x + 5] = (90, 90, 95)
        gt[18:118, x:x + 5] = 2 + k
    rgb = np.clip(rgb.astype(np.int16) + rng.integers(-3, 4, rgb.shape), 0, 255).astype(np.uint8)
    fg = gt > 0
    assert all(0.1 < (gt == g).sum() / fg.sum() < 0.3 for g in (2, 3, 4, 5))
    post = PostConfig().for_backend("classical")
    raw, scores = segment_classical(rgb, fg, None)
    parts, _ = clean_part_map(raw, fg, post, scores)
    legs = {np.bincount(parts[gt == g]).argmax() for g in (2, 3, 4, 5)}
    assert len(legs) == 1 and legs != {np.bincount(parts[gt == 1]).argmax()}
    # with grouping off they stay four parts
    raw, scores = segment_classical(rgb, fg, None, ClassicalConfig(group_colour=0))
    parts, _ = clean_part_map(raw, fg, post, scores)
    assert len({np.bincount(parts[gt == g]).argmax() for g in (2, 3, 4, 5)}) == 4


def test_two_small_regions_choosing_each_other_merge():
    from physlabel.segment.classical import ClassicalConfig, _Graph

    labels = np.ones((20, 20), np.int32)  # red, large
    labels[5:9, 5:8] = 2  # two 12 px green fragments side by side
    labels[5:9, 8:11] = 3
    lab = np.zeros((20, 20, 3), np.float32)
    lab[labels == 1] = (10.0, 60.0, 40.0)
    lab[labels > 1] = (10.0, -50.0, 30.0)
    graph = _Graph(labels, lab, np.zeros((20, 20), np.float32), None, ClassicalConfig())
    graph.merge_all(threshold=-1.0)
    rep = graph.absorb_small(min_pixels=20)
    assert rep[2] == rep[3] != rep[1]


def test_fragments_join_only_a_neighbour_that_costs_little():
    """The fragment pass (fragment_area, fragment_cost): a piece below the area joins its
    cheapest neighbour only when that merge costs at most the cap; a small part of another
    colour stays."""
    from physlabel.segment.classical import ClassicalConfig, _Graph

    labels = np.ones((20, 20), np.int32)
    labels[5:9, 5:9] = 2  # a 16 px piece of slightly other red: a highlight's fragment
    labels[12:16, 12:16] = 3  # a 16 px green part
    lab = np.zeros((20, 20, 3), np.float32)
    lab[labels == 1] = (10.0, 60.0, 40.0)
    lab[labels == 2] = (10.0, 52.0, 34.0)
    lab[labels == 3] = (10.0, -50.0, 30.0)
    cfg = ClassicalConfig()
    graph = _Graph(labels, lab, np.zeros((20, 20), np.float32), None, cfg)
    graph.merge_all(threshold=-1.0)
    rep = graph.absorb_small(min_pixels=20, max_cost=3 * 10.0)
    assert rep[2] == rep[1] != rep[3]
    assert cfg.fragment_area > 0 and cfg.fragment_cost * cfg.threshold < 100  # the pass is on by default


def test_neighbouring_fragments_of_unrelated_colours_join_each_other():
    """The pieces a shiny surface breaks into (a spoon mirroring a cup and a saucer): each
    too unlike its neighbours for the fragment pass, but neighbouring fragments join each
    other at fragment_cluster_cost x the threshold; a fragment far from them in colour, and
    the large part around, stay."""
    from physlabel.segment.classical import ClassicalConfig, _Graph

    labels = np.ones((24, 24), np.int32)
    for piece, x in zip((2, 3, 4, 5), (2, 6, 10, 14)):  # four 16 px pieces in a row
        labels[5:9, x:x + 4] = piece
    lab = np.zeros((24, 24, 3), np.float32)
    for piece, colour in {1: (10.0, -60.0, -60.0), 2: (10.0, 0.0, 0.0), 3: (10.0, 40.0, 0.0),
                          4: (10.0, 40.0, 40.0), 5: (10.0, -40.0, 60.0)}.items():
        lab[labels == piece] = colour  # 2-3 and 3-4 cost 40, 4-5 82, each to 1 more than 84
    cfg = ClassicalConfig()
    graph = _Graph(labels, lab, np.zeros((24, 24), np.float32), None, cfg)
    graph.merge_all(threshold=-1.0)
    rep = graph.absorb_small(min_pixels=20, max_cost=cfg.fragment_cost * cfg.threshold)
    assert len({rep[p] for p in (1, 2, 3, 4, 5)}) == 5  # 40 is past the fragment pass's cap
    rep = graph.join_fragment_clusters(max_pixels=20, max_cost=cfg.fragment_cluster_cost * cfg.threshold,
                                       max_cluster=60)
    assert rep[2] == rep[3] == rep[4] and len({rep[1], rep[2], rep[5]}) == 3
    assert cfg.fragment_cluster_cost * cfg.threshold > 40  # the pass is on by default and reaches them


def test_fragment_clusters_stop_growing_at_their_area_cap():
    """Twelve strips, each a little off its neighbour's colour and far off at the other end:
    joined pair by pair they would chain into one region across the object; the joined
    region stops at max_cluster pixels."""
    from physlabel.segment.classical import ClassicalConfig, _Graph

    labels = np.ones((40, 48), np.int32)
    lab = np.zeros((40, 48, 3), np.float32)
    lab[...] = (10.0, -60.0, -60.0)
    for k in range(12):  # strips 2..13, 4 px wide, 16 rows: 64 px each
        labels[4:20, 4 * k:4 * k + 4] = k + 2
        lab[4:20, 4 * k:4 * k + 4] = (10.0, 15.0 * k, 0.0)
    graph = _Graph(labels, lab, np.zeros((40, 48), np.float32), None, ClassicalConfig())
    graph.merge_all(threshold=-1.0)
    rep = graph.join_fragment_clusters(max_pixels=100, max_cost=20.0, max_cluster=200)
    sizes = np.bincount(rep[labels].ravel())
    strips = {rep[k + 2] for k in range(12)}
    assert len(strips) >= 4 and max(sizes[r] for r in strips) <= 200 and rep[1] not in strips


def test_classical_groups_alike_fragments_whatever_their_shapes():
    """The two visible arcs of a saucer on either side of a pot: one part of one look, in
    two small pieces of different shapes (a block and a thin strip: the shape tests of
    repeated pieces keep them apart); a small piece of another colour stays its own part."""
    from physlabel.segment.classical import ClassicalConfig, segment_classical

    rng = np.random.default_rng(0)
    rgb = np.full((128, 128, 3), 245, np.uint8)
    gt = np.zeros((128, 128), np.int32)
    rgb[20:100, 30:100] = (200, 60, 50)  # the pot
    gt[20:100, 30:100] = 1
    rgb[88:98, 22:30] = (40, 90, 160)  # saucer, left: a block
    gt[88:98, 22:30] = 2
    rgb[70:98, 100:103] = (40, 90, 160)  # saucer, right: a strip
    gt[70:98, 100:103] = 2
    rgb[30:40, 22:30] = (60, 160, 60)  # a small green knob
    gt[30:40, 22:30] = 3
    rgb = np.clip(rgb.astype(np.int16) + rng.integers(-3, 4, rgb.shape), 0, 255).astype(np.uint8)
    fg = gt > 0
    assert all(n < 0.02 * fg.sum() for n in (80, 84, (gt == 3).sum()))  # each piece a fragment
    post = PostConfig().for_backend("classical")
    raw, scores = segment_classical(rgb, fg, None)
    parts, _ = clean_part_map(raw, fg, post, scores)
    left, right, knob, pot = parts[93, 26], parts[84, 101], parts[35, 26], parts[60, 60]
    assert left == right and len({left, knob, pot}) == 3
    # without the fragment rule (fragment_area 0) the shapes keep the arcs apart
    raw, scores = segment_classical(rgb, fg, None, ClassicalConfig(fragment_area=0))
    parts, _ = clean_part_map(raw, fg, post, scores)
    assert parts[93, 26] != parts[84, 101]


def _strip_scene(size: int = 256):
    """A body of two halves with a 2 px band of a third label between them (the blended
    pixels along a colour edge), and a 2 px wide stem standing on the upper half."""
    fg = np.zeros((size, size), bool)
    labels = np.zeros((size, size), np.int32)
    fg[60:220, 40:216] = True
    labels[60:139, 40:216] = 1
    labels[139:141, 40:216] = 2  # the band
    labels[141:220, 40:216] = 3
    fg[10:60, 120:122] = True
    labels[10:60, 120:122] = 4  # the stem: thin, but against the background
    return labels, fg


def test_strips_between_parts_join_a_neighbour_and_thin_parts_against_the_background_stay():
    labels, fg = _strip_scene()
    parts, _ = clean_part_map(labels, fg, PostConfig().for_backend("classical"))
    band, stem = parts[139:141, 40:216], parts[10:60, 120:122]
    assert np.unique(band).size == 1 and band[0, 0] in (parts[100, 100], parts[180, 100])  # merged
    assert np.unique(stem).size == 1 and stem[0, 0] not in (parts[100, 100], parts[180, 100], 0)  # kept
    assert len(np.unique(parts[fg])) == 3
    # off (0, and sam2's default): every part stays
    for cfg in (PostConfig(strip_width=0).for_backend("classical"), PostConfig().for_backend("sam2")):
        kept, _ = clean_part_map(labels, fg, replace(cfg, min_part_area=0.0, sliver_width=0))
        assert len(np.unique(kept[fg])) == 4
    # the width is a fraction of the view's side: the same scene at twice the size, twice as wide
    big_labels = cv2.resize(labels, (512, 512), interpolation=cv2.INTER_NEAREST)
    big_fg = cv2.resize(fg.astype(np.uint8), (512, 512), interpolation=cv2.INTER_NEAREST) > 0
    big, _ = clean_part_map(big_labels, big_fg, PostConfig().for_backend("classical"))
    assert len(np.unique(big[big_fg])) == 3


def _srgb(linear: np.ndarray) -> np.ndarray:
    x = np.clip(linear, 0, 1)
    return (np.where(x <= 0.0031308, x * 12.92, 1.055 * x ** (1 / 2.4) - 0.055) * 255).round().astype(np.uint8)


def _glossy_scene(kind: str, size: int = 128):
    """A red glaze (part 1, linear RGB, light added to it as a physical highlight would be)
    beside a part of another hue (2); no depth. kind "band": a soft glossy band across the
    part; "spot": a bright highlight on a shaded ball."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:size, 0:size] / size
    lin = np.full((size, size, 3), 0.8)
    gt = np.zeros((size, size), np.int32)
    glaze = np.array([0.45, 0.05, 0.03])
    if kind == "band":
        part = (xx > 0.06) & (xx < 0.7) & (yy > 0.1) & (yy < 0.9)
        light = glaze + 0.35 * np.exp(-((xx - 0.38) ** 2) / (2 * 0.06 ** 2))[..., None]
        other, colour = (xx > 0.75) & (xx < 0.95) & (yy > 0.1) & (yy < 0.9), (0.45, 0.16, 0.02)  # orange
    else:
        part = (xx - 0.42) ** 2 + (yy - 0.5) ** 2 < 0.33 ** 2
        shade = np.exp(-4.5 * np.clip(xx - 0.15, 0, 1))[..., None]
        light = glaze * shade + 0.9 * np.exp(-((xx - 0.3) ** 2 + (yy - 0.38) ** 2) / 0.035 ** 2)[..., None]
        other, colour = (xx > 0.78) & (xx < 0.95) & (yy > 0.2) & (yy < 0.8), (0.04, 0.08, 0.4)  # blue
    gt[part], gt[other] = 1, 2
    lin[part] = light[part]
    lin[other] = colour
    rgb = _srgb(lin).astype(np.int16) + rng.integers(-2, 3, (size, size, 3))
    return np.clip(rgb, 0, 255).astype(np.uint8), gt


def _colour_only_parts(rgb, gt, **cfg):
    from physlabel.segment.classical import ClassicalConfig, segment_classical

    raw, scores = segment_classical(rgb, gt > 0, None, replace(ClassicalConfig(), **cfg))
    parts, _ = clean_part_map(raw, gt > 0, PostConfig().for_backend("classical"), scores)
    return parts


def test_dichromatic_distance_forgives_shading_and_highlights_not_hue():
    from physlabel.segment.classical import ClassicalConfig, dichromatic_distance

    cfg = ClassicalConfig().colour_only()
    red = np.array([0.45, 0.05, 0.03])
    colours = np.array([red, red * 0.2, red + 0.3, [0.45, 0.25, 0.02], [0.4, 0.4, 0.38]])
    d = dichromatic_distance(colours, np.zeros(4, int), np.arange(1, 5), cfg)
    assert d[0] < 0.25 * cfg.threshold and d[1] < 0.25 * cfg.threshold  # shaded, highlighted
    assert d[2] > cfg.threshold  # orange-yellow: another hue
    assert np.isinf(d[3])  # grey has no hue to compare


def test_colour_only_merging_keeps_a_glossy_band_in_its_part():
    """Without depth, a soft highlight band across a red glaze does not cut it (it did, into
    three to five parts), while an orange part beside it stays apart."""
    rgb, gt = _glossy_scene("band")
    parts = _colour_only_parts(rgb, gt)
    assert min(_best_ious(gt, parts)) > 0.95
    before = _colour_only_parts(rgb, gt, no_depth_hue_weight=0.0, no_depth_highlight_share=0.0)
    assert min(_best_ious(gt, before)) < 0.8


def test_highlight_spot_joins_the_part_it_lies_on():
    rgb, gt = _glossy_scene("spot")
    parts = _colour_only_parts(rgb, gt)
    assert len(np.unique(parts[gt == 1])) == 1 and min(_best_ious(gt, parts)) > 0.95
    kept_apart = _colour_only_parts(rgb, gt, no_depth_highlight_share=0.0)
    assert len(np.unique(kept_apart[gt == 1])) > 1


def test_colour_only_fragment_joins_a_part_a_little_off_its_colour_not_a_clearly_other_one():
    """Without depth a fragment (1 % of the object) a little off its part's colour joins it
    (it stayed a part of its own at 1.7 x the threshold); a clearly bluer one stays apart."""
    rng = np.random.default_rng(0)
    fg = np.ones((96, 96), bool)
    for blue, joins in ((30, True), (60, False)):
        rgb = np.clip(np.array([60, 110, 60]) + rng.integers(-2, 3, (96, 96, 3)), 0, 255)
        rgb[40:50, 40:50] = (60, 110, 60 + blue)
        parts = _colour_only_parts(rgb.astype(np.uint8), fg.astype(np.int32))
        assert (parts[45, 45] == parts[5, 5]) == joins, blue
    rgb[40:50, 40:50] = (60, 110, 90)
    parts = _colour_only_parts(rgb.astype(np.uint8), fg.astype(np.int32), no_depth_fragment_cost=1.7)
    assert parts[45, 45] != parts[5, 5]


def test_white_label_on_a_grey_part_is_no_highlight():
    """A grey part has no hue to tell a highlight from a white label or button on it."""
    rng = np.random.default_rng(0)
    rgb = np.clip(100 + rng.integers(-2, 3, (64, 64, 3)), 0, 255).astype(np.uint8)
    rgb[28:36, 28:36] = 250
    gt = np.ones((64, 64), np.int32)
    gt[28:36, 28:36] = 2
    parts = _colour_only_parts(rgb, gt)
    assert parts[32, 32] != parts[5, 5] and min(_best_ious(gt, parts)) > 0.7


def test_grabcut_foreground_is_the_same_whatever_opencv_drew_before():
    """k-means++ and GrabCut draw from OpenCV's per-thread RNG; the mask of a photo must not
    depend on what the worker did before it (it did, by up to 23 pixels here)."""
    from physlabel.segment.foreground import grabcut_foreground

    yy, xx = np.mgrid[0:160, 0:160]
    for seed in range(6):
        rng = np.random.default_rng(seed)
        wood = 110 + 40 * np.sin(xx / 3.0 + 2 * np.sin(yy / 17.0)) + rng.normal(0, 12, (160, 160))
        rgb = np.stack([wood, wood * 0.7, wood * 0.45], -1)
        obj = (xx - 80) ** 2 / 45 ** 2 + (yy - 85) ** 2 / 38 ** 2 < 1
        rgb[obj] = np.array([150, 40, 35]) + rng.normal(0, 25, (int(obj.sum()), 3))
        rgb = np.clip(rgb, 0, 255).astype(np.uint8)
        first = grabcut_foreground(rgb)
        cv2.setRNGSeed(1000 + seed)
        cv2.kmeans(rng.random((50, 3)).astype(np.float32), 3, None, (cv2.TERM_CRITERIA_MAX_ITER, 5, 1), 1,
                   cv2.KMEANS_PP_CENTERS)
        assert np.array_equal(first, grabcut_foreground(rgb)), seed


def test_material_purity_charges_only_parts_that_mix_materials():
    from physlabel.score import _material_purity

    gt = np.zeros((10, 10), np.int32)
    gt[:, :4], gt[:, 4:7], gt[:, 7:9] = 1, 2, 3  # 40 + 30 wood px, 20 steel px, 10 background
    record = {"gt": {"parts": {"1": {"material": "wood"}, "2": {"material": "wood"}, "3": {"material": "steel"}}}}
    one_wood = np.where(gt == 3, 2, np.where(gt > 0, 1, 0))  # the two wood parts merged
    assert _material_purity(gt, one_wood, record) == (90, 90)
    mixed = np.where(gt >= 2, 2, gt)  # the second wood part and the steel one merged
    assert _material_purity(gt, mixed, record) == (70, 90)  # the steel pixels took wood
    missed = one_wood.copy()
    missed[:, 0] = 0  # ten wood pixels left out of the object
    assert _material_purity(gt, missed, record) == (80, 90)


def test_a_view_that_could_not_be_read_is_retried_next_run(tmp_path):
    """A view image missing from disk (an I/O failure, unlike a bad image) keeps the object's
    record as incomplete, so the next run tries it again; it used to stay "done" with the
    view failed for good, even after the file was back."""
    ws = _workspace(tmp_path, n=1, views=2)
    (object_id,) = ws.object_ids()
    image = ws.object_file(object_id, ws.object_record(object_id)["views"][0]["image"])
    kept = image.read_bytes()
    image.unlink()
    report = segment(ws, progress=False)
    assert report.counts["partial"] == 1 and report.exit_code == 1
    record = ws.read_record("segment", object_id)
    assert "could not be read" in record["incomplete"] and record["views"]["001"]["status"] == "ok"
    image.write_bytes(kept)
    assert segment(ws, progress=False).counts["done"] == 1
    record = ws.read_record("segment", object_id)
    assert "incomplete" not in record and {v["status"] for v in record["views"].values()} == {"ok"}
    assert segment(ws, progress=False).counts["skipped"] == 1
