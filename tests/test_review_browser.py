"""The review page in a real browser: headless Chromium (Debian's package) driven by
Playwright. Skipped with the reason where no Chromium is installed; with CI set they fail
instead (.ci/run installs it)."""
import os

import numpy as np
import pytest

import factories as f

from physlabel.physics import part_physics
from physlabel.review import browser
from physlabel.review import corrections as rc
from physlabel.shards import decode_row
from physlabel.stages.rasterize import rasterize
from test_review import Served, labelled_ws, lock_held_elsewhere, part_entries, view_rows

WAIT_MS = 60_000  # generous: the browser waits for a condition, never a fixed sleep


@pytest.fixture(scope="module")
def chromium():
    why = browser.missing()
    if why:
        if os.environ.get("CI"):
            pytest.fail(f"browser tests cannot run in CI: {why}")
        pytest.skip(why)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        yield p


@pytest.fixture
def page(chromium, tmp_path):
    ctx = browser.launch(chromium, tmp_path / "profile")  # a fresh profile per test
    ctx.set_default_timeout(WAIT_MS)
    errors = []
    pg = ctx.new_page()
    pg.on("pageerror", lambda exc: errors.append(str(exc)))
    yield pg
    ctx.close()
    assert not errors, f"script errors on the page: {errors}"


def test_queue_then_keyboard_correction_is_written_and_rasterized(page, tmp_path):
    ws = labelled_ws(tmp_path, n=2)
    rasterize(ws, progress=False)
    with Served(ws) as s:
        page.goto(s.url)
        first = page.locator("tr.qrow").first
        assert "no label" in first.inner_text() and first.get_attribute("data-key") == "obj00/000:2"
        page.keyboard.press("j")
        page.keyboard.press("k")  # back on the first row
        page.keyboard.press("Enter")
        page.wait_for_url("**/objects/obj00.html#000:2")
        page.wait_for_selector("#detail h2:has-text('view 000 · part 2')")
        key = "1234567890-="[ws.materials.names.index("rubber")]  # the legend's key for rubber
        page.fill("#reviewer", "ana")
        page.locator("body").click(position={"x": 5, "y": 5})  # focus off the input: keys go to the page
        page.keyboard.press(key)
        page.wait_for_selector("#banner.ok:has-text('saved: obj00 view 000 part 2 → rubber')")
        # after the reload the page shows the human label and the part is still selected
        assert "human" in page.inner_text("#label") and "rubber" in page.inner_text("#label")
        stroke = page.locator("path.outline[data-key='000:2']").evaluate("el => getComputedStyle(el).stroke")
        colour = next(m for m in page.evaluate("JSON.parse(document.getElementById('data').textContent).materials")
                      if m["name"] == "rubber")["colour"]
        assert stroke == "rgb({}, {}, {})".format(*(int(colour[i:i + 2], 16) for i in (1, 3, 5)))
        page.keyboard.press("n")  # the next part, by keyboard (the corrected one keeps its place)
        page.wait_for_selector("#detail h2:not(:has-text('view 000 · part 2'))")
        assert page.evaluate("location.hash") not in ("#000:2", "")
    (c,) = rc.read_corrections(ws, "obj00")
    assert (c.view, c.part, c.material, c.shore_scale, c.reviewer, c.stale) == ("000", 2, "rubber",
                                                                                 ws.materials["rubber"].shore.scale, "ana", None)
    assert c.before == {"material": None, "source": None}
    rasterize(ws, progress=False)
    (row,) = view_rows(ws, "obj00", "000")
    assert {e[:2] for e in part_entries(row, 2)} == {("rubber", "human")}
    maps, part2 = decode_row(row), f.part_map(0) == 2  # the part's pixels now carry rubber's physics
    expected = part_physics(ws.materials["rubber"], (c.shore_min + c.shore_max) / 2, c.shore_scale)
    assert np.allclose(maps["friction"][part2], expected.friction) and np.allclose(maps["density"][part2], expected.density)
    assert np.allclose(maps["youngs_modulus"][part2], expected.youngs_modulus, rtol=1e-6)


def test_track_correction_with_the_mouse_and_the_summary(page, tmp_path):
    ws = labelled_ws(tmp_path, n=1)
    labels = [{"view": v, "part": 1, "material": "wood", "shore_scale": "D", "shore_min": 40, "shore_max": 60,
               "refined": True, "track": "t0"} for v in ("000", "001", "002")]
    tracks = [{"track": "t0", "members": [[v, 1] for v in ("000", "001", "002")], "votes": {"wood": 2, "steel": 1},
               "winner": "wood", "margin": 0.3333}]
    ws.write_record("refine", "obj00", {"upstream": ws.record_fingerprint("query", "obj00"), "labels": labels,
                                        "tracks": tracks, "composite": {"status": "ok", "corrections": []}})
    with Served(ws) as s:
        page.goto(f"{s.url}objects/obj00.html")
        page.locator("path.outline[data-key='001:1']").click(force=True)  # pick the part on the picture
        page.wait_for_selector("#detail h2:has-text('view 001 · part 1 · track t0 (3 views)')")
        assert "views disagree" in page.inner_text("#detail")
        page.check("#track")
        page.select_option("#material", "steel")
        page.fill("#lo", "70")
        page.fill("#hi", "85")
        page.click("#save")
        page.wait_for_selector("#banner.ok:has-text('3 parts of track t0')")
        page.goto(f"{s.url}summary.html")
        assert "3 in force, 0 stale" in page.inner_text("body")
        assert page.locator("svg[aria-label^='Material distribution'] rect").count() >= 2
        assert page.locator("#changes").inner_text().count("wood") == 1  # wood -> steel, 3 parts
    got = {(c.view, c.part): (c.material, c.shore_min, c.shore_max, c.scope) for c in rc.read_corrections(ws, "obj00")}
    assert got == {(v, 1): ("steel", 70, 85, "track") for v in ("000", "001", "002")}


def test_the_page_says_who_holds_the_lock(page, tmp_path):
    ws = labelled_ws(tmp_path, n=1)
    with lock_held_elsewhere(ws, "physlabel refine (browser test)"), Served(ws) as s:
        page.goto(f"{s.url}objects/obj00.html#000:2")
        page.wait_for_selector("#detail h2:has-text('part 2')")
        page.keyboard.press("1")
        page.wait_for_selector("#banner.err:has-text('physlabel refine (browser test)')")
        assert "nothing was written" in page.inner_text("#banner")
    assert not ws.has_record("review", "obj00")


def test_the_static_export_opens_from_disk_read_only(page, tmp_path):
    from physlabel.review.export import export

    ws = labelled_ws(tmp_path, n=2)
    export(ws, tmp_path / "out")
    page.goto((tmp_path / "out" / "index.html").as_uri())
    page.locator("tr.qrow").first.click()
    page.wait_for_selector("#detail h2")
    assert page.locator("#save").is_disabled()
    assert page.evaluate("document.querySelector('.stage img').naturalWidth") > 0  # pictures load from files
    assert page.evaluate("document.querySelector('img.panel').complete && document.querySelector('img.panel').naturalWidth") > 0
    page.keyboard.press("1")
    page.wait_for_selector("#banner.err:has-text('static export')")
    assert not ws.has_record("review", "obj00")
