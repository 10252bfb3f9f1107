"""The synthetic corpus: layout contract, exact geometry, mass, determinism, CLI."""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from physlabel.cli.main import cli
from physlabel.errors import UserError
from physlabel.material_table import load_table
from physlabel.synth import synthesize
from physlabel.synth.corpus import split_of
from physlabel.synth.geometry import Box, Ellipsoid, Frustum, Solid, hollow_box, hollow_frustum, rotation
from physlabel.synth.templates import TEMPLATES, make_object

NAME = re.compile(r"^[A-Za-z0-9_.-]+$")


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "corpus"
    synthesize(out, objects=8, views=3, size=96, seed=3, progress=False)
    return out


def _objects(out: Path) -> list[Path]:
    dirs = sorted(p for p in out.iterdir() if p.is_dir())
    assert dirs, "no object folders"
    return dirs


def _load_view(obj: Path, view: str):
    rgba = np.asarray(Image.open(obj / f"{view}.png"))
    parts = np.asarray(Image.open(obj / "gt" / "parts" / f"{view}.png"))
    depth = np.load(obj / "depth" / f"{view}.npy")
    return rgba, parts, depth


def test_files_follow_the_folder_layout(corpus):
    table = load_table()
    objs = _objects(corpus)
    assert len(objs) == 8
    for obj in objs:
        assert NAME.match(obj.name)
        cams = json.loads((obj / "cameras.json").read_text())["views"]
        stems = sorted(p.stem for p in obj.glob("*.png"))
        assert stems == sorted(cams) and len(stems) == 3
        parts_gt = json.loads((obj / "gt" / "parts.json").read_text())["parts"]
        assert 2 <= len(parts_gt) <= 7
        seen = set()
        for view, cam in cams.items():
            assert NAME.match(view)
            K, c2w = np.array(cam["K"]), np.array(cam["c2w"])
            assert K.shape == (3, 3) and c2w.shape == (4, 4)
            assert np.allclose(K[2], [0, 0, 1]) and K[0, 1] == 0 and K[1, 0] == 0
            assert np.allclose(c2w[3], [0, 0, 0, 1])
            R = c2w[:3, :3]
            assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
            rgba, parts, depth = _load_view(obj, view)
            assert rgba.shape == (cam["height"], cam["width"], 4) and rgba.dtype == np.uint8
            assert 0 <= K[0, 2] < cam["width"] and 0 <= K[1, 2] < cam["height"]
            assert parts.shape == rgba.shape[:2] and parts.dtype in (np.uint8, np.uint16)
            assert depth.shape == rgba.shape[:2] and depth.dtype == np.float32
            mask = parts > 0
            assert mask.any() and not mask.all()
            assert set(np.unique(rgba[..., 3])) <= {0, 255}
            assert np.array_equal(rgba[..., 3] > 0, mask)
            assert np.all(np.isfinite(depth))
            assert np.array_equal(depth > 0, mask)
            # The object is in front of the camera at a plausible distance (metres).
            assert 0.05 < depth[mask].min() and depth[mask].max() < 20
            seen |= set(np.unique(parts[mask]).tolist())
        assert seen <= {int(k) for k in parts_gt}
        for pid, p in parts_gt.items():
            m = table[p["material"]]
            assert p["shore_scale"] == m.shore.scale
            assert m.shore.min <= p["shore"] <= m.shore.max
            assert p["volume_m3"] > 0 and isinstance(p["name"], str)
        meta = json.loads((obj / "meta.json").read_text())
        assert meta["split"] in ("train", "validation", "test") and meta["mass_kg"] > 0
        assert not list(obj.rglob("*.partial"))


def test_background_is_light_so_foreground_is_separable(corpus):
    for obj in _objects(corpus):
        rgba, parts, _ = _load_view(obj, "000")
        bg = rgba[..., :3][parts == 0].astype(float)
        assert bg.mean() > 200 and bg.std() < 12  # plain backdrop: light, near uniform


def _unproject(K, c2w, u, v, z):
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    pc = np.stack([x, y, z], axis=1)
    return pc @ c2w[:3, :3].T + c2w[:3, 3]


def _project(K, c2w, p):
    w2c = np.linalg.inv(c2w)
    pc = p @ w2c[:3, :3].T + w2c[:3, 3]
    z = pc[:, 2]
    return K[0, 0] * pc[:, 0] / z + K[0, 2], K[1, 1] * pc[:, 1] / z + K[1, 2], z


def test_part_ids_are_geometrically_consistent_across_views(corpus):
    checked = 0
    for obj in _objects(corpus):
        cams = json.loads((obj / "cameras.json").read_text())["views"]
        views = {v: _load_view(obj, v) for v in cams}
        for vi in cams:
            _, parts_i, depth_i = views[vi]
            v_idx, u_idx = np.nonzero(parts_i)
            Ki, Ci = np.array(cams[vi]["K"]), np.array(cams[vi]["c2w"])
            world = _unproject(Ki, Ci, u_idx.astype(float), v_idx.astype(float), depth_i[v_idx, u_idx].astype(float))
            ids_i = parts_i[v_idx, u_idx]
            # Source pixels inside their part's region: contact lines between parts are ambiguous.
            pad = np.pad(parts_i, 1)
            interior = np.all([pad[v_idx + 1 + dv, u_idx + 1 + du] == ids_i for dv in (-1, 0, 1) for du in (-1, 0, 1)], axis=0)
            for vj in cams:
                if vj == vi:
                    continue
                _, parts_j, depth_j = views[vj]
                Kj, Cj = np.array(cams[vj]["K"]), np.array(cams[vj]["c2w"])
                u, v, z = _project(Kj, Cj, world)
                ui, vv = np.round(u).astype(int), np.round(v).astype(int)
                H, W = parts_j.shape
                ok = (ui >= 1) & (ui < W - 1) & (vv >= 1) & (vv < H - 1) & (z > 0)
                ui, vv, z, ids = ui[ok], vv[ok], z[ok], ids_i[ok]
                # Visible in view j: the 3x3 neighbourhood is one part and its depth agrees
                # with the point's depth within the local depth variation (sub-pixel offset).
                nb_parts = np.stack([parts_j[vv + dv, ui + du] for dv in (-1, 0, 1) for du in (-1, 0, 1)])
                uniform = np.all(nb_parts == nb_parts[4], axis=0) & (nb_parts[4] > 0)
                # Inverse depth of view j, predicted at the exact sub-pixel position (linear
                # in pixels for planes); the point is visible where its own depth agrees.
                with np.errstate(divide="ignore"):
                    inv = np.where(depth_j > 0, 1 / depth_j.astype(float), 0)
                gx = (inv[vv, ui + 1] - inv[vv, ui - 1]) / 2
                gy = (inv[vv + 1, ui] - inv[vv - 1, ui]) / 2
                pred = inv[vv, ui] + gx * (u[ok] - ui) + gy * (v[ok] - vv)
                # Skip creases and steps, where a one-pixel linear prediction is meaningless.
                smooth = ((np.abs(inv[vv, ui + 1] - 2 * inv[vv, ui] + inv[vv, ui - 1]) < 2e-3 * inv[vv, ui])
                          & (np.abs(inv[vv + 1, ui] - 2 * inv[vv, ui] + inv[vv - 1, ui]) < 2e-3 * inv[vv, ui]))
                # Not grazing (< 2 % depth change per pixel), so the tolerance below is below the
                # thinnest wall or film (0.5 mm) at the object's distance.
                steep = np.abs(gx) + np.abs(gy) > 2e-2 * inv[vv, ui]
                visible = uniform & smooth & ~steep & interior[ok] & (np.abs(pred * z - 1) < 3e-4)
                assert np.array_equal(parts_j[vv, ui][visible], ids[visible]), f"{obj.name} {vi}->{vj}"
                checked += int(visible.sum())
                # Occluded or not, a point lies inside view j's silhouette (1 px slack for
                # rounding; interior points only, as parts thinner than a pixel can fall between
                # pixel rays): this catches pose or depth errors that would merely hide points
                # from the id check.
                mask_j = np.pad(parts_j > 0, 1)
                grown = np.any([mask_j[1 + dv:1 + dv + H, 1 + du:1 + du + W] for dv in (-1, 0, 1) for du in (-1, 0, 1)], axis=0)
                off = 1 - grown[vv, ui][interior[ok]].mean()
                assert off < 0.005, f"{obj.name} {vi}->{vj}: {off:.2%} of the points off the silhouette"
                assert ok.mean() > 0.99  # the object is framed in every view
    assert checked > 2000  # the id check did look at many points


def test_mass_is_density_times_volume(corpus):
    table = load_table()
    for obj in _objects(corpus):
        parts = json.loads((obj / "gt" / "parts.json").read_text())["parts"]
        expected = sum(table[p["material"]].density.typ * p["volume_m3"] for p in parts.values())
        mass = json.loads((obj / "meta.json").read_text())["mass_kg"]
        assert mass == pytest.approx(expected, rel=1e-12)
        assert 0.005 < mass < 300  # household objects


def _mc_volume(inside, lo, hi, n, rng):
    p = rng.uniform(lo, hi, size=(n, 3))
    frac = inside(p).mean()
    return frac * np.prod(hi - lo), frac


@pytest.mark.parametrize("shape", [
    Solid(Box((0.1, 0, 0.2), (0.1, 0.05, 0.2), rotation("z", 0.4))),
    Solid(Frustum((0, 0, 0), 0.05, 0.09, 0.2, rotation("x", 0.3))),
    Solid(Ellipsoid((0, 0, 0), (0.03, 0.05, 0.08))),
    hollow_frustum((0, 0, 0), 0.05, 0.08, 0.12, 0.006, 0.01, None),
    hollow_frustum((0, 0, 0), 0.15, 0.1, 0.2, 0.01, None, None),
    hollow_frustum((0, 0, 0), 0.04, 0.04, 0.2, 0.004, 0.004, 0.004),
    hollow_box((0, 0, 0), (0.3, 0.2, 0.15), 0.01, 0.02, None),
    hollow_box((0, 0, 0), (0.3, 0.2, 0.15), 0.01, 0.01, 0.01),
])
def test_analytic_volumes_match_monte_carlo(shape):
    rng = np.random.default_rng(0)
    c = shape.corners()
    lo, hi = c.min(axis=0), c.max(axis=0)
    mc, frac = _mc_volume(shape.inside, lo, hi, 400_000, rng)
    se = np.sqrt(frac * (1 - frac) / 400_000) / frac
    assert shape.volume == pytest.approx(mc, rel=5 * se + 1e-3)


def test_template_parts_do_not_overlap_and_volumes_are_exact():
    # The mass model sums part volumes, so parts must not share material volume.
    rng = np.random.default_rng(11)
    for k, name in enumerate(TEMPLATES):
        spec = make_object(np.random.default_rng([5, k]), template=name)
        lo, hi = spec.bounds()
        p = rng.uniform(lo, hi, size=(300_000, 3))
        count = np.zeros(len(p), int)
        for part in spec.parts:
            inside = np.zeros(len(p), bool)
            for s in part.shapes:
                inside |= s.inside(p)
            count += inside
            frac = inside.mean()
            if frac * len(p) > 2000:  # thin films are too small for a sampled volume check
                se = np.sqrt(frac * (1 - frac) / len(p)) / frac
                assert part.volume_m3 == pytest.approx(frac * np.prod(hi - lo), rel=5 * se + 1e-3), (name, part.name)
        assert (count > 1).sum() == 0, f"{name}: parts overlap"


def test_same_seed_is_byte_identical_and_seeds_differ(tmp_path):
    opts = dict(objects=2, views=2, size=48, progress=False)
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    synthesize(a, seed=7, **opts)
    synthesize(b, seed=7, **opts)
    synthesize(c, seed=8, **opts)

    def files(root):
        return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}

    fa, fb, fc = files(a), files(b), files(c)
    assert fa == fb
    assert fa.keys() == fc.keys()
    assert [k for k in fa if fa[k] != fc[k] and k.endswith(".png")], "another seed gave the same images"
    # A rerun skips finished objects and regenerates unfinished ones identically.
    (b / "obj_00001" / "meta.json").unlink()
    (b / "obj_00001" / "000.png").write_bytes(b"junk")
    summary = synthesize(b, seed=7, **opts)
    assert (summary.written, summary.skipped) == (1, 1)
    assert files(b) == fa
    with pytest.raises(UserError):
        synthesize(b, seed=7, objects=2, views=3, size=48, progress=False)  # other options


def test_splits_and_material_frequencies():
    splits = [split_of(0, i) for i in range(200)]
    assert splits == [split_of(0, i) for i in range(200)]
    share = {s: splits.count(s) / 200 for s in ("train", "validation", "test")}
    assert share["train"] == pytest.approx(0.70, abs=0.04)
    assert share["validation"] == pytest.approx(0.15, abs=0.04)
    assert share["test"] == pytest.approx(0.15, abs=0.04)
    assert splits != [split_of(1, i) for i in range(200)]
    counts: dict[str, int] = {}
    several = 0
    for i in range(300):
        spec = make_object(np.random.default_rng([0, i]))
        mats = [p.material for p in spec.parts]
        several += len(set(mats)) < len(mats)
        for m in mats:
            counts[m] = counts.get(m, 0) + 1
    assert set(counts) == set(load_table().names)  # every material occurs
    assert max(counts.values()) > 4 * min(counts.values())  # not uniform
    assert several > 30  # objects with several parts of one material


def test_cli_synth(tmp_path):
    runner = CliRunner()
    out = tmp_path / "out"
    res = runner.invoke(cli, ["synth", str(out), "--objects", "2", "--views", "2", "--size", "48",
                              "--seed", "4", "--background", "clutter", "--preview"])
    assert res.exit_code == 0, res.output
    assert (out / "preview.png").exists()
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == ["obj_00000", "obj_00001"]
    assert np.asarray(Image.open(out / "obj_00000" / "001.png")).shape == (48, 48, 4)
    assert json.loads((out / "synth.json").read_text())["background"] == "clutter"
    for bad in (["--size", "3"], ["--objects", "0"], ["--background", "dark"]):
        res = runner.invoke(cli, ["synth", str(tmp_path / "bad"), *bad])
        # A UserError: raised through the group, or already turned into one line + exit 2.
        one_line = res.exit_code == 2 and "error" in res.output.lower() and "Traceback" not in res.output
        assert isinstance(res.exception, UserError) or one_line, (bad, res.output)
        assert not (tmp_path / "bad").exists()
    res = runner.invoke(cli, ["synth", "--help"])
    assert res.exit_code == 0 and "--background" in res.output and "--preview" in res.output


def test_photo_style_keeps_the_ground_truth_and_hides_it_from_the_photos(tmp_path):
    """`--background photo`: the same objects and cameras as the plain corpus, photographed
    in a room: JPEG without alpha or masks, scene depth everywhere, the object's own depth
    and part ids (occluded pixels removed) in gt/ only."""
    opts = dict(objects=2, views=3, size=64, seed=5, progress=False)
    plain, photo, again = tmp_path / "plain", tmp_path / "photo", tmp_path / "again"
    synthesize(plain, **opts)
    synthesize(photo, background="photo", **opts)
    synthesize(again, background="photo", **opts)
    files = lambda root: {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}  # noqa: E731
    assert files(photo) == files(again)
    for obj in _objects(photo):
        ref = plain / obj.name
        assert (obj / "gt" / "parts.json").read_bytes() == (ref / "gt" / "parts.json").read_bytes()
        assert (obj / "meta.json").read_bytes() == (ref / "meta.json").read_bytes()
        assert (obj / "cameras.json").read_bytes() == (ref / "cameras.json").read_bytes()
        assert not (obj / "masks").exists() and not list(obj.glob("*.png"))
        for view in ("000", "001", "002"):
            with Image.open(obj / f"{view}.jpg") as im:
                assert im.format == "JPEG" and im.mode == "RGB"
                rgb = np.asarray(im)
            parts = np.asarray(Image.open(obj / "gt" / "parts" / f"{view}.png"))
            ref_parts = np.asarray(Image.open(ref / "gt" / "parts" / f"{view}.png"))
            obj_depth = np.load(obj / "gt" / "depth" / f"{view}.npy")
            scene = np.load(obj / "depth" / f"{view}.npy")
            seen = parts > 0
            # occluders only hide the object: what is visible has the plain corpus's part ids
            assert seen.any() and not (seen & (ref_parts == 0)).any()
            assert np.array_equal(parts[seen], ref_parts[seen])
            assert np.array_equal(obj_depth > 0, seen)
            assert np.array_equal(obj_depth[seen], np.load(ref / "depth" / f"{view}.npy")[seen])
            assert np.all(np.isfinite(scene)) and (scene > 0).all()  # the room has depth too
            assert np.array_equal(scene[seen], obj_depth[seen])
            assert rgb[~seen].std() > 12  # a textured room, not a backdrop
        extra = json.loads((obj / "gt" / "synth.json").read_text())
        assert extra["background"] == "photo" and len(extra["photo"]["lights"]) >= 2
