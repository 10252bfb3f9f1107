import json

import pytest

import factories as f
from physlabel.ingest import ingest
from physlabel.material_table import load_table
from physlabel.query.stage import QueryStage
from physlabel.refine.composite import parse_corrections
from physlabel.refine.stage import RefineStage
from physlabel.refine.vote import vote
from physlabel.score import score_correspondence, score_materials
from physlabel.stages.runner import run_stage
from physlabel.synth import synthesize
from physlabel.vlm.fake_server import FakeVLMServer
from physlabel.workspace import Workspace


@pytest.fixture(scope="module")
def synth_src(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "src"
    synthesize(out, objects=6, views=5, size=96, seed=11, progress=False)
    return out


def _ws(src, dest, *, cameras=True):
    if not cameras:
        for cams in src.glob("*/cameras.json"):
            cams.rename(cams.with_suffix(".hidden"))
    try:
        ingest(src, dest, progress=False)
    finally:
        for cams in src.glob("*/cameras.hidden"):
            cams.rename(cams.with_suffix(".json"))
    ws = Workspace.open(dest)
    for o in ws.object_ids():
        f.segment_record(ws, o)  # ground-truth part maps as the segmentation
    return ws


def test_geometric_tracks_follow_the_physical_parts(synth_src, tmp_path):
    ws = _ws(synth_src, tmp_path / "ws")
    run_stage(ws, QueryStage(backend="mock", backend_options={"noise": 0.0}), progress=False)
    run_stage(ws, RefineStage(backend="mock", composite=False), progress=False)
    rec = ws.read_record("refine", ws.object_ids()[0])
    assert rec["correspondence"]["method"] == "geometric"
    corr = score_correspondence(ws)
    assert corr["pair_precision"] > 0.97 and corr["pair_recall"] > 0.85


def _join_tracks(ws, object_id, keep, gone):
    """Rewrite the object's refine record as if correspondence had joined track `gone` into `keep`."""
    rec = ws.read_record("refine", object_id)
    for t in rec["tracks"]:
        if t["track"] == gone:
            t["track"] = keep
    ws.write_record("refine", object_id, rec)


def test_material_pair_precision_forgives_joined_parts_of_one_finish_only(synth_src, tmp_path):
    ws = _ws(synth_src, tmp_path / "ws")
    run_stage(ws, QueryStage(backend="mock", backend_options={"noise": 0.0}), progress=False)
    run_stage(ws, RefineStage(backend="mock", composite=False), progress=False)
    before = score_correspondence(ws)
    # pairs of single-part tracks (segmentation = ground truth): (object, track, track, one material?)
    pairs = []
    for o in ws.object_ids():
        gt = {int(k): v["material"] for k, v in ws.object_record(o)["gt"]["parts"].items()}
        tracks = {t["track"]: {int(m[1]) for m in t["members"]} for t in ws.read_record("refine", o)["tracks"]
                  if len({m[0] for m in t["members"]}) >= 2}
        pure = {tid: next(iter(ids)) for tid, ids in tracks.items() if len(ids) == 1}
        pairs += [(o, a, b, gt[pure[a]] == gt[pure[b]]) for a in pure for b in pure if a < b and pure[a] != pure[b]]
    same = next((p[:3] for p in pairs if p[3]), None)
    # the other join touches neither of the first pair's tracks
    other = next((p[:3] for p in pairs if not p[3] and (p[0] != same[0] or not {p[1], p[2]} & {same[1], same[2]})),
                 None) if same else None
    assert same and other, "the corpus needs two parts of one material and two of different ones"
    assert before["material_pair_precision"] == 1.0  # ground truth as the segmentation: pure tracks
    _join_tracks(ws, *same)
    joined_alike = score_correspondence(ws)
    assert joined_alike["pair_precision"] < before["pair_precision"]
    assert joined_alike["material_pair_precision"] == 1.0
    _join_tracks(ws, *other)
    joined_unlike = score_correspondence(ws)
    assert joined_unlike["material_pair_precision"] < before["material_pair_precision"]


def test_appearance_tracks_without_cameras(synth_src, tmp_path):
    ws = _ws(synth_src, tmp_path / "ws", cameras=False)
    run_stage(ws, QueryStage(backend="mock", backend_options={"noise": 0.0}), progress=False)
    run_stage(ws, RefineStage(backend="mock", composite=False), progress=False)
    assert ws.read_record("refine", ws.object_ids()[0])["correspondence"]["method"] == "appearance"
    corr = score_correspondence(ws)
    assert corr["pair_precision"] > 0.6 and corr["pair_recall"] > 0.3


def test_refinement_repairs_noisy_labels(synth_src, tmp_path):
    ws = _ws(synth_src, tmp_path / "ws")
    run_stage(ws, QueryStage(backend="mock", backend_options={"noise": 0.3, "seed": 5}), progress=False)
    run_stage(ws, RefineStage(backend="mock", backend_options={"refine_noise": 0.05}, preview=True), progress=False)
    acc = score_materials(ws)
    assert acc["raw"]["accuracy"] < 0.85
    assert acc["refined"]["accuracy"] >= 0.95
    o = ws.object_ids()[0]
    rec = ws.read_record("refine", o)
    assert rec["composite"]["status"] == "ok" and rec["mock"] is True
    assert any(t["changed"] for t in rec["tracks"] if t.get("winner"))
    assert (ws.object_dir(o) / "refine" / "composite.jpg").is_file() and (ws.object_dir(o) / "refine" / "result.png").is_file()
    # every (view, part) of a track carries the track's winner
    for t in rec["tracks"]:
        mats = {l["material"] for l in rec["labels"] if l["track"] == t["track"] and l["refined"]}
        assert len(mats) <= 1


def test_failed_composite_keeps_the_vote_counts_it_and_is_retried(synth_src, tmp_path):
    ws = _ws(synth_src, tmp_path / "ws")
    run_stage(ws, QueryStage(backend="mock", backend_options={"noise": 0.3}), progress=False)
    n = len(ws.object_ids())
    with FakeVLMServer(faults=lambda i: "500") as server:
        opts = {"url": server.url, "model": "m", "max_retries": 1, "backoff_base": 0.01}
        report = run_stage(ws, RefineStage(backend="http", backend_options=opts), progress=False)
    # counted and explained, not "done": the run exits non-zero and the report says why
    assert report.counts["done"] == 0 and report.counts["partial"] == n and report.exit_code == 1
    assert "composite correction failed (server error (HTTP 500: injected: engine dead)" in report.summary()
    assert ws.read_report("refine")["composite"] == {"failed": n}
    for o, rec in ws.iter_records("refine"):
        assert rec["composite"]["status"] == "failed" and rec["composite"]["error_kind"] == "http_5xx"
        # the vote's labels: every member of a multi-view track carries its winner
        for t in rec["tracks"]:
            if t.get("winner") and len(t["members"]) > 1:
                assert {l["material"] for l in rec["labels"] if l["track"] == t["track"]} == {t["winner"]}
    # the server is back: the next run asks again and finishes every object
    with FakeVLMServer() as server:
        opts = {"url": server.url, "model": "m"}
        report = run_stage(ws, RefineStage(backend="http", backend_options=opts), progress=False)
        assert len(server.requests) == n
    assert report.counts["done"] == n and report.exit_code == 0 and not ws.failures("refine")


def test_single_view_objects_get_raw_labels(tmp_path):
    f.folder_object(tmp_path / "src", "one", views=1)
    ws = _ws(tmp_path / "src", tmp_path / "ws")
    run_stage(ws, QueryStage(backend="mock"), progress=False)
    run_stage(ws, RefineStage(backend="mock"), progress=False)
    rec = ws.read_record("refine", "one")
    assert rec["composite"]["status"] == "skipped" and rec["labels"] and not any(l["refined"] for l in rec["labels"])


def test_composite_answer_validation():
    tags = {"V0": "000", "V1": "001"}
    parts = {"000": {1, 2}, "001": {1}}
    text = json.dumps({"corrections": [{"view": "V0", "part": 2, "material": "wood"},
                                       {"view": "V7", "part": 1, "material": "wood"},
                                       {"view": "V1", "part": 5, "material": "wood"},
                                       {"view": "V1", "part": 1, "material": "kryptonite"}]})
    good, dropped = parse_corrections(text, tags, parts, ["wood", "steel"])
    assert good == [{"view": "000", "part": 2, "material": "wood"}]
    assert len(dropped) == 3 and "V7" in dropped[0]
    assert parse_corrections("nonsense", tags, parts, ["wood"])[0] is None


def test_vote_ties_shore_and_corrections():
    table = load_table()
    a = lambda m, c, lo=40, hi=60, s="D": {"material": m, "confidence": c, "shore_min": lo, "shore_max": hi, "shore_scale": s}
    raw = {("v0", 1): a("wood", 0.9, 50, 60), ("v1", 1): a("plastic", 0.6), ("v2", 1): a("wood", 0.8, 54, 70),
           ("v3", 1): a("plastic", 0.55)}
    labels, summary = vote([[("v0", 1), ("v1", 1), ("v2", 1), ("v3", 1)]], raw, {}, table, refined=True)
    assert summary[0]["winner"] == "wood"  # 2-2 tie, broken by summed confidence
    assert {l["material"] for l in labels} == {"wood"}
    assert labels[0]["shore_min"] == 52 and labels[0]["shore_max"] == 65  # medians of the winner's answers
    labels, summary = vote([[("v0", 1), ("v1", 1)]], {("v0", 1): a("wood", 0.9)}, {("v0", 1): "steel", ("v1", 1): "steel"},
                           table, refined=True)
    steel = table["steel"].shore
    assert summary[0]["winner"] == "steel" and labels[1]["shore_scale"] == steel.scale
    assert labels[1]["shore_min"] == round(steel.min)


def test_refine_cli(cli_run, synth_src, tmp_path):
    ws = _ws(synth_src, tmp_path / "ws")
    cli_run("query", ws.root, "--noise", "0.3", "-q")
    result = cli_run("refine", ws.root, "-q", "--preview")
    assert "refine:" in result.output and f"{len(ws.object_ids())} done" in result.output


def _synth_views(src, object_id):
    """ViewParts of one synth object with its ground-truth part maps as the segmentation."""
    import numpy as np
    from PIL import Image

    from physlabel.refine.correspondence import ViewParts

    root = src / object_id
    cams = json.loads((root / "cameras.json").read_text())["views"]
    out = []
    for name, cam in sorted(cams.items()):
        out.append(ViewParts(name=name, parts=np.asarray(Image.open(root / "gt" / "parts" / f"{name}.png")).astype(np.int32),
                             rgb=np.asarray(Image.open(root / f"{name}.png").convert("RGB")),
                             depth=np.load(root / "depth" / f"{name}.npy"), K=np.asarray(cam["K"]),
                             c2w=np.asarray(cam["c2w"])))
    return out


def _largest_part(view):
    import numpy as np

    counts = np.bincount(view.parts.ravel())
    counts[0] = 0
    return int(np.argmax(counts))


def test_a_part_split_in_one_view_joins_its_track_with_every_piece(synth_src):
    import numpy as np

    from physlabel.refine.correspondence import build_tracks

    views = _synth_views(synth_src, "obj_00000")
    first = views[0]
    part = _largest_part(first)
    ys, xs = np.nonzero(first.parts == part)
    piece = int(first.parts.max()) + 1
    first.parts[ys[xs > np.median(xs)], xs[xs > np.median(xs)]] = piece  # right half: a second piece
    tracks = build_tracks(views).track_of()
    assert tracks[(first.name, part)] == tracks[(first.name, piece)]
    others = [(v.name, part) for v in views[1:] if (v.parts == part).sum() > 50]
    assert others and all(tracks[m] == tracks[(first.name, part)] for m in others)


def test_an_under_segmented_region_does_not_join_two_parts(synth_src):
    import numpy as np

    from physlabel.refine.correspondence import build_tracks

    views = _synth_views(synth_src, "obj_00000")
    first = views[0]
    ids = [int(p) for p in np.unique(first.parts) if p > 0]
    a, b = sorted(ids, key=lambda p: -(first.parts == p).sum())[:2]
    first.parts[first.parts == b] = a  # one region over two parts in the first view only
    tracks = build_tracks(views).track_of()
    both = [v for v in views[1:] if (v.parts == a).sum() > 50 and (v.parts == b).sum() > 50]
    assert both and all(tracks[(v.name, a)] != tracks[(v.name, b)] for v in both)


def test_correlated_mock_noise_repeats_the_wrong_answer_in_every_view():
    from physlabel.vlm.mock import MockBackend

    def answers(corr):
        mock = MockBackend(noise=0.5, noise_correlation=corr, seed=3)
        return [[mock._query({"key": f"obj/{v:03d}/{p}", "truth": "wood", "truth_shore": 40.0 + p})["material"]
                 for v in range(6)] for p in range(40)]

    correlated, independent = answers(1.0), answers(0.0)
    assert all(len(set(views)) == 1 for views in correlated)  # one draw per ground-truth part
    assert any(len(set(views)) > 1 for views in independent)
    wrong = sum(views[0] != "wood" for views in correlated)
    assert 0 < wrong < 40
    assert "noise_correlation" in MockBackend.identity_options


def test_score_heads_with_the_vote_and_flags_the_oracle_composite(synth_src, tmp_path):
    ws = _ws(synth_src, tmp_path / "ws")
    run_stage(ws, QueryStage(backend="mock", backend_options={"noise": 0.3, "seed": 5}), progress=False)
    run_stage(ws, RefineStage(backend="mock", backend_options={"refine_noise": 0.0}), progress=False)
    rec = ws.read_record("refine", ws.object_ids()[0])
    assert rec["vote_labels"] and all(set(l) == {"view", "part", "material"} for l in rec["vote_labels"])
    acc = score_materials(ws)
    assert acc["headline"].startswith("vote")
    assert "ground truth" in acc["refined"]["composite"]
    # the composite (an oracle here) corrects what the vote left wrong: refined differs from the vote
    assert acc["refined"]["accuracy"] != acc["vote"]["accuracy"]
    run_stage(ws, RefineStage(backend="mock", composite=False), force=True, progress=False)
    acc = score_materials(ws)
    assert acc["vote"]["accuracy"] == acc["refined"]["accuracy"] and "composite" not in acc["refined"]


def _cut_by_height(view, part, z_cut, piece):
    """Relabel the pixels of `part` whose world height lies above z_cut as `piece`."""
    import numpy as np

    ys, xs = np.nonzero((view.parts == part) & (view.depth > 0))
    cam = (np.linalg.inv(view.K) @ np.stack([xs, ys, np.ones_like(xs)]).astype(float)) * view.depth[ys, xs]
    z = (view.c2w[:3, :3] @ cam + view.c2w[:3, 3:4])[2]
    view.parts[ys[z > z_cut], xs[z > z_cut]] = piece


def test_a_part_split_the_same_way_in_every_view_is_one_track(synth_src):
    """Two surfaces of one part (cut at one world height in all but the first view, which
    sees the part whole) end in one track: same colour, touching, bridged by the first view.
    (obj_00004's largest part: wood whose grain leaves its colour even; a marbled or grained
    part whose halves differ in colour stays two tracks, MAX_CHROMA / MAX_AB.)"""
    import numpy as np

    from physlabel.refine.correspondence import build_tracks, join_surfaces

    views = _synth_views(synth_src, "obj_00004")
    first = views[0]
    part = _largest_part(first)
    ys, xs = np.nonzero((first.parts == part) & (first.depth > 0))
    cam = (np.linalg.inv(first.K) @ np.stack([xs, ys, np.ones_like(xs)]).astype(float)) * first.depth[ys, xs]
    z_cut = float(np.median((first.c2w[:3, :3] @ cam + first.c2w[:3, 3:4])[2]))
    piece = int(max(v.parts.max() for v in views)) + 1
    for v in views[1:]:
        _cut_by_height(v, part, z_cut, piece)
    cut = [v for v in views[1:] if (v.parts == part).sum() > 50 and (v.parts == piece).sum() > 50]
    assert len(cut) >= 2
    tracks = build_tracks(views).track_of()
    assert len({tracks[(v.name, p)] for v in cut for p in (part, piece)}) == 1
    # a different part (another ground-truth id) stays out of it
    others = {tracks[(v.name, q)] for v in views for q in v.part_ids() if q not in (part, piece)}
    assert tracks[(cut[0].name, part)] not in others
    # the surface pass alone joins the two surfaces' tracks (the first two passes now join
    # them here too, through the first view's whole region) and keeps the other parts out
    import numpy as np

    from physlabel.refine.correspondence import all_overlaps

    rng = np.random.default_rng(0)
    upper = [(v.name, piece) for v in views[1:] if (v.parts == piece).any()]
    lower = [(v.name, part) for v in views if (v.parts == part).any()]
    others = {p for v in views for p in v.part_ids()} - {part, piece}
    rest = [[(v.name, p) for v in views if (v.parts == p).any()] for p in sorted(others)]
    joined = join_surfaces([lower, upper, *rest], views, all_overlaps(views, rng), rng)
    assert sorted(lower + upper) in joined  # one track, and no other part in it


def test_a_region_over_two_parts_matches_the_larger_part_more_strongly_than_the_smaller(synth_src):
    """Same-finish parts (a bookcase's back and shelves) are often one region in some views.
    Such a region holds all of the smaller part's samples, so by the stronger overlap
    direction alone the smaller part's regions of the other views matched it as strongly
    (1.0) as the larger part's own regions, and tracks mixed both parts (clean corpus, seed
    0: pair precision 0.84). Edges weigh both directions (geometric mean): the region's
    edge to the smaller part's region is weaker than to the larger part's."""
    import numpy as np

    from physlabel.refine.correspondence import build_tracks

    views = _synth_views(synth_src, "obj_00000")
    first = views[0]
    ids = [int(p) for p in np.unique(first.parts) if p > 0]
    a, b = sorted(ids, key=lambda p: -(first.parts == p).sum())[:2]
    first.parts[first.parts == b] = a  # one region over both parts in the first view
    tracks = build_tracks(views)
    weight = {(tuple(e["a"]), tuple(e["b"])): e["weight"] for e in tracks.edges}
    weight.update({(y, x): w for (x, y), w in list(weight.items())})
    apart = [v for v in views[1:] if (v.parts == a).sum() > 50 and (v.parts == b).sum() > 50]
    assert apart
    for v in apart:
        to_a, to_b = weight.get(((first.name, a), (v.name, a)), 0.0), weight.get(((first.name, a), (v.name, b)), 0.0)
        assert to_a > to_b + 0.1, (v.name, to_a, to_b)
    # and the track of the region is the larger part's
    track = tracks.track_of()
    assert all(track[(first.name, a)] == track[(v.name, a)] for v in apart)
