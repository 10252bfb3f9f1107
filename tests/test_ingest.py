import json

import numpy as np
import pytest

import factories as f
from physlabel.ingest import ingest
from physlabel.ingest.abo import weight_to_kg
from physlabel.workspace import Workspace


def _ingest(src, ws, **kw):
    return ingest(src, ws, progress=False, **kw), Workspace.open(ws)


def test_folder_with_cameras_depth_and_ground_truth(tmp_path):
    f.folder_object(tmp_path / "src", "mug1", views=3, meta={"mass_kg": 0.4, "split": "test"})
    report, ws = _ingest(tmp_path / "src", tmp_path / "ws")
    assert report.counts["done"] == 1
    rec = ws.object_record("mug1")
    assert rec["split"] == "test" and rec["split_from"] == "source" and rec["mass_kg"] == 0.4
    assert [v["name"] for v in rec["views"]] == ["000", "001", "002"]
    v = rec["views"][1]
    assert np.allclose(v["K"], f.K) and np.allclose(v["c2w"], f.pose(1))
    depth = np.load(ws.object_file("mug1", v["depth"]))
    assert depth.shape == (f.H, f.W) and np.allclose(depth[f.part_map(1) > 0], 2.0)
    # the original PNG bytes are reused, alpha became the mask
    assert ws.object_file("mug1", v["image"]).read_bytes() == (tmp_path / "src/mug1/001.png").read_bytes()
    assert v["mask"] and rec["gt"]["parts"]["2"]["material"] == "rubber"


def test_views_option_picks_evenly(tmp_path):
    f.folder_object(tmp_path / "src", "a", views=5)
    _, ws = _ingest(tmp_path / "src", tmp_path / "ws", views=3)
    assert [v["name"] for v in ws.object_record("a")["views"]] == ["000", "002", "004"]


def test_abo_with_listing_mass_and_pose_flip(tmp_path):
    f.abo_object(tmp_path / "src", "B073P5PZ5P", views=2)
    f.abo_object(tmp_path / "src", "B0OUNCES", views=2, weight=[{"unit": "ounces", "value": 16}])
    (tmp_path / "src" / "train_test_split.csv").write_text("B073P5PZ5P,TEST,1,0\n")
    report, ws = _ingest(tmp_path / "src", tmp_path / "ws")
    assert ws.info["layout"] == "abo" and report.counts["done"] == 2
    rec = ws.object_record("B073P5PZ5P")
    assert rec["mass_kg"] == pytest.approx(2.5 * 0.45359237)
    assert ws.object_record("B0OUNCES")["mass_kg"] == pytest.approx(0.45359237)
    assert rec["split"] == "test"
    view = rec["views"][1]
    assert view["name"] == "0_1" and np.allclose(view["c2w"], f.pose(1))
    assert view["mask"] is not None


@pytest.mark.parametrize("weight,kg", [
    ([{"normalized_value": {"unit": "pounds", "value": 2.5}, "unit": "pounds", "value": 2.5}], 1.133980925),
    ([{"unit": "grams", "value": 500}], 0.5),
    ([{"unit": "kilograms", "value": 3}], 3.0),
    ([{"unit": "furlongs", "value": 3}], None),
    (None, None),
])
def test_weight_units(weight, kg):
    assert weight_to_kg(weight) == (pytest.approx(kg) if kg else None)


def test_abo500_scene(tmp_path):
    f.abo500_scene(tmp_path / "src", "B07B4DBBVX_ATVPDKIKX0DER", split="val", mass=3.25)
    report, ws = _ingest(tmp_path / "src", tmp_path / "ws")
    assert ws.info["layout"] == "abo500"
    rec = ws.object_record("B07B4DBBVX_ATVPDKIKX0DER")
    assert rec["split"] == "validation" and rec["mass_kg"] == 3.25
    assert np.allclose(rec["views"][0]["c2w"], f.pose(0)) and np.allclose(rec["views"][0]["K"], f.K)


def test_bad_items_are_recorded_and_the_rest_goes_on(tmp_path):
    src = tmp_path / "src"
    f.folder_object(src, "good")
    f.folder_object(src, "truncated", views=2)
    data = (src / "truncated" / "000.png").read_bytes()
    (src / "truncated" / "000.png").write_bytes(data[: len(data) // 2])
    (src / "truncated" / "001.png").write_bytes(b"")
    f.folder_object(src, "badcam", views=2)
    cams = json.loads((src / "badcam" / "cameras.json").read_text())
    cams["views"]["000"]["width"] = 99
    cams["views"]["001"]["file"] = "../good/000.png"
    (src / "badcam" / "cameras.json").write_text(json.dumps(cams))
    f.folder_object(src, "missing", views=2)
    cams = json.loads((src / "missing" / "cameras.json").read_text())
    cams["views"]["007"] = cams["views"]["000"]
    (src / "missing" / "cameras.json").write_text(json.dumps(cams))
    report, ws = _ingest(src, tmp_path / "ws")
    assert ws.object_ids() == ["good", "missing"]
    failures = ws.failures("ingest")
    assert "truncated" in failures["truncated"] or "empty" in failures["truncated"]
    assert "escapes" in failures["badcam"]
    missing = ws.object_record("missing")["failed_views"]
    assert missing == [{"view": "007", "reason": "missing view: cameras.json names 007 but no image exists"}]
    # rerun: finished objects are skipped, failed ones tried again
    again = ingest(src, tmp_path / "ws", progress=False)
    assert again.counts["skipped"] == 2 and again.counts["failed"] == 2


def test_inconsistent_camera_size_fails_that_view(tmp_path):
    src = tmp_path / "src"
    f.folder_object(src, "cam", views=2)
    cams = json.loads((src / "cam" / "cameras.json").read_text())
    cams["views"]["000"]["width"] = 99
    (src / "cam" / "cameras.json").write_text(json.dumps(cams))
    _, ws = _ingest(src, tmp_path / "ws")
    failed = ws.object_record("cam")["failed_views"]
    assert failed[0]["view"] == "000" and "inconsistent cameras" in failed[0]["reason"]


def test_abo500_path_escape_is_refused(tmp_path):
    root = f.abo500_scene(tmp_path / "src", "X1_ATV")
    tf = json.loads((root / "transforms.json").read_text())
    tf["frames"][0]["file_path"] = "../../../../etc/passwd"
    tf["frames"][1]["file_path"] = "/etc/passwd"
    (root / "transforms.json").write_text(json.dumps(tf))
    _, ws = _ingest(tmp_path / "src", tmp_path / "ws")
    assert "X1_ATV" in ws.failures("ingest")
    assert "escapes" in ws.failures("ingest")["X1_ATV"] or "absolute" in ws.failures("ingest")["X1_ATV"]


def test_hash_split_is_deterministic_and_spread(tmp_path):
    from physlabel.ingest.common import hash_split
    splits = [hash_split(f"obj{i}") for i in range(2000)]
    assert splits == [hash_split(f"obj{i}") for i in range(2000)]
    assert 0.75 < splits.count("train") / 2000 < 0.85 and splits.count("test") > 100


def test_cli_errors_are_one_line(cli_run, tmp_path):
    result = cli_run("ingest", tmp_path / "nope", tmp_path / "ws", ok=False)
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert result.output.strip().count("\n") == 0 and "is not a folder" in result.output
    result = cli_run("status", tmp_path / "nowhere", ok=False)
    assert result.exit_code == 2 and "not a physlabel workspace" in result.output


def test_sideways_phone_photo_is_stored_upright_for_every_reader(tmp_path):
    """A JPEG whose EXIF orientation says "turn 90°" (as phones write): OpenCV's decoder
    turns it and PIL's does not, so the record said 320x240 while segment's maps were
    240x320 and the shards paired unturned JPEG bytes with turned maps."""
    from PIL import Image

    from physlabel.imageio import load_image, read_label_png, read_rgb
    from physlabel.segment.stage import segment

    stored = np.zeros((240, 320, 3), np.uint8)
    stored[:, :160] = (200, 40, 40)  # the red half is on the left as stored
    stored[:, 160:] = (40, 40, 200)
    stored[100:140] = 230
    exif = Image.Exif()
    exif[0x0112] = 6  # shown turned 90° clockwise: the red half on top
    (tmp_path / "src" / "phone").mkdir(parents=True)
    Image.fromarray(stored).save(tmp_path / "src" / "phone" / "000.jpg", exif=exif.tobytes(), quality=95)
    upright = np.rot90(stored, -1)
    loaded = load_image(tmp_path / "src" / "phone" / "000.jpg")
    assert loaded.size == (240, 320) and loaded.reencoded
    assert np.abs(loaded.rgb.astype(int) - upright).mean() < 4  # JPEG noise only

    report, ws = _ingest(tmp_path / "src", tmp_path / "ws")
    view = ws.object_record("phone")["views"][0]
    assert (view["width"], view["height"]) == (240, 320)
    image = ws.object_file("phone", view["image"])
    with Image.open(image) as im:  # as `datasets` and other PIL readers decode the shards
        assert np.array_equal(np.asarray(im.convert("RGB")), read_rgb(image))
        assert im.getexif().get(0x0112, 1) == 1
    segment(ws, progress=False)
    entry = ws.read_record("segment", "phone")["views"]["000"]
    assert read_label_png(ws.object_file("phone", entry["parts"])).shape == (320, 240)


def test_webp_and_bmp_views_are_stored_as_png_with_their_pixels_and_a_tiff_is_no_view(tmp_path):
    """Photos come as WebP (web scrapes) and BMP too: the folder layout listed only PNG and
    JPEG, and said of such an object "no view images". A TIFF beside the views is as often a
    depth or data map as a photo, and stays out (as a view it came out black)."""
    from PIL import Image

    from physlabel.imageio import read_rgb

    rng = np.random.default_rng(0)
    pixels = rng.integers(0, 256, (40, 48, 3), dtype=np.uint8)
    (tmp_path / "src" / "mixed").mkdir(parents=True)
    Image.fromarray(pixels).save(tmp_path / "src" / "mixed" / "000.webp", lossless=True)
    Image.fromarray(pixels).save(tmp_path / "src" / "mixed" / "001.bmp")
    Image.fromarray(np.full((40, 48), 1.5, np.float32)).save(tmp_path / "src" / "mixed" / "000_depth.tif")
    report, ws = _ingest(tmp_path / "src", tmp_path / "ws")
    assert report.counts["done"] == 1
    views = ws.object_record("mixed")["views"]
    assert [v["name"] for v in views] == ["000", "001"]
    for view in views:
        image = ws.object_file("mixed", view["image"])
        assert image.suffix == ".png" and np.array_equal(read_rgb(image), pixels), view["name"]


def test_a_folder_of_photos_in_an_unread_format_says_what_it_holds(tmp_path):
    (tmp_path / "src" / "phone" / "more").mkdir(parents=True)
    for name in ("IMG_0001.HEIC", "IMG_0002.HEIC", "notes.txt"):
        (tmp_path / "src" / "phone" / name).write_bytes(b"x")
    report, _ = _ingest(tmp_path / "src", tmp_path / "ws")
    assert report.counts["failed"] == 1
    reason = " ".join(report.reasons)
    assert "no view images" in reason and "(it holds 2 .heic, 1 .txt, 1 folder;" in reason
    assert ".webp" in reason and ".bmp" in reason  # every kind it would have read is named


def test_animations_multi_page_files_and_data_maps_are_refused_naming_why(tmp_path):
    """A file of several full-size frames has no one image to take (the first frame was
    taken silently), nor has a map of floating-point values; a phone's MPO JPEG, whose extra
    image is a preview, is its first image, and so is a TIFF whose second page is its
    thumbnail (a reduced-resolution page)."""
    from PIL import Image, TiffImagePlugin

    from physlabel.errors import ItemError
    from physlabel.imageio import load_image, read_rgb

    def save_two_frames(path, **kw):  # fresh images each time: a save leaves its settings on them
        first, second = (Image.fromarray(np.full((32, 32, 3), c, np.uint8)) for c in (60, 200))
        first.save(path, save_all=True, append_images=[second], **kw)

    for name, file, kw in (("anim", "000.webp", {}), ("apng", "000.png", {}), ("phone", "000.jpg", {"format": "MPO"})):
        (tmp_path / "src" / name).mkdir(parents=True)
        save_two_frames(tmp_path / "src" / name / file, **kw)
    report, ws = _ingest(tmp_path / "src", tmp_path / "ws")
    assert report.counts["done"] == 1 and report.counts["failed"] == 2
    reasons = " ".join(report.reasons)
    assert "000.webp holds 2 frames" in reasons and "000.png holds 2 frames" in reasons
    view = ws.object_record("phone")["views"][0]
    assert read_rgb(ws.object_file("phone", view["image"])).mean() < 100  # the first image

    # TIFFs reach load_image through predict and ABO-500's paths
    save_two_frames(tmp_path / "pages.tif")
    with pytest.raises(ItemError, match="pages.tif holds 2 frames"):
        load_image(tmp_path / "pages.tif")
    thumb = Image.fromarray(np.full((16, 16, 3), 200, np.uint8))
    with TiffImagePlugin.AppendingTiffWriter(str(tmp_path / "thumbnail.tif"), new=True) as out:
        for page, subfile_type in ((Image.fromarray(np.full((32, 32, 3), 60, np.uint8)), 0), (thumb, 1)):
            # NewSubfileType 1: a reduced-resolution copy
            page.save(out, format="TIFF", tiffinfo={254: subfile_type})
            out.newFrame()
    assert load_image(tmp_path / "thumbnail.tif").rgb.mean() < 100
    Image.fromarray(np.full((32, 32), 0.4, np.float32)).save(tmp_path / "depth.tif")
    with pytest.raises(ItemError, match="depth.tif holds floating-point values"):
        load_image(tmp_path / "depth.tif")



@pytest.mark.filterwarnings("ignore:Corrupt EXIF data")  # PIL says so of the damaged TIFF
def test_a_damaged_frame_index_is_an_unreadable_image_not_a_crash(tmp_path):
    """Counting frames reads the file past its first image: a TIFF whose pointer to a next
    page is garbage, or an animation cut short, raised TypeError / struct.error (an
    "unexpected" failure, and predict stopped) where it is an unreadable image."""
    import io
    import struct

    from PIL import Image

    from physlabel.errors import ItemError
    from physlabel.imageio import load_image

    buf = io.BytesIO()
    Image.fromarray(np.full((32, 32, 3), 9, np.uint8)).save(buf, "TIFF")
    data = bytearray(buf.getvalue())
    assert data[:2] == b"II"  # little-endian, as PIL writes
    ifd = struct.unpack("<I", data[4:8])[0]
    entries = struct.unpack("<H", data[ifd:ifd + 2])[0]
    at = ifd + 2 + 12 * entries  # the offset of the next page's directory
    data[at:at + 4] = struct.pack("<I", len(data) - 3)
    frames = [Image.fromarray(np.full((32, 32, 3), c, np.uint8)) for c in (60, 200, 120)]
    gif = io.BytesIO()
    frames[0].save(gif, "GIF", save_all=True, append_images=frames[1:])
    for name, damaged in (("pages.tif", bytes(data)), ("cut.gif", gif.getvalue()[:len(gif.getvalue()) // 2 + 60])):
        with pytest.raises(ItemError, match=f"{name} is unreadable or truncated"):
            load_image(tmp_path / name, data=damaged)
