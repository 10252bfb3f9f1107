"""Foreground on any background: which prior the estimator takes, and what each one keeps."""
from __future__ import annotations

import numpy as np
import pytest

from physlabel.errors import ItemError
from physlabel.ingest import ingest
from physlabel.segment.foreground import MASK_HINT, estimate_foreground, grabcut_foreground
from physlabel.segment.stage import SegmentStage
from physlabel.synth.cameras import Camera, look_at, pixel_rays
from physlabel.synth.geometry import Box, Solid
from physlabel.synth.render import cast
from physlabel.workspace import Workspace


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def _cast_scene(shapes, eye, target, half_fov_deg, size):
    """Scene depth (a floor at z = 0, a wall at x = -3 around the shapes) and part ids as
    the camera at `eye` looking at `target` sees them, and its K."""
    f_px = (size / 2) / np.tan(np.radians(half_fov_deg))
    c = (size - 1) / 2
    eye = np.asarray(eye, float)
    cam = Camera(np.array([[f_px, 0, c], [0, f_px, c], [0, 0, 1.0]]), look_at(eye, np.asarray(target, float)), size, size)
    dirs = pixel_rays(cam)
    depth, part, _, _ = cast(shapes, cam, dirs)
    with np.errstate(divide="ignore"):
        t_floor = np.where(dirs[:, 2] < 0, -eye[2] / dirs[:, 2], np.inf)
        t_wall = np.where(dirs[:, 0] < 0, (-3.0 - eye[0]) / dirs[:, 0], np.inf)
    depth = np.where(part > 0, depth, np.minimum(t_floor, t_wall))
    return depth.reshape(size, size).astype(np.float32), part.reshape(size, size), cam.K


def _scene(size=96):
    """Scene depth of a camera 30 deg above a floor: the object (a box at the origin), an
    occluder in front of its lower half, another box standing apart behind it, a wall."""
    shapes = [(1, Solid(Box((0, 0, 0.35), (0.25, 0.25, 0.35)))),
              (2, Solid(Box((0.75, 0.05, 0.1), (0.08, 0.12, 0.1)))),  # occluder, between camera and object
              (3, Solid(Box((-1.2, 0.6, 0.3), (0.2, 0.2, 0.3))))]  # another object, apart and behind
    return _cast_scene(shapes, (2.2, 0.0, 1.3), (0, 0, 0.3), 20, size)


def test_scene_depth_keeps_the_object_without_occluder_floor_or_other_objects():
    depth, part, K = _scene()
    assert (part == 2).any() and (part == 3).any() and (depth > 0).all()
    rng = np.random.default_rng(0)
    rgb = rng.integers(60, 200, depth.shape + (3,), dtype=np.uint8)  # colour says nothing here
    fg = estimate_foreground(rgb, depth, K)
    assert _iou(fg, part == 1) > 0.95
    assert not (fg & (part == 2)).any() and not (fg & (part == 3)).any()


def test_object_only_depth_is_the_mask():
    depth = np.zeros((64, 64), np.float32)
    depth[20:50, 10:40] = 1.5
    rgb = np.full((64, 64, 3), 128, np.uint8)
    assert np.array_equal(estimate_foreground(rgb, depth), depth > 0)


def _textured(size=128, seed=0):
    """A wooden-table-like background: strong stripes and noise, no uniform border."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size]
    grain = 0.5 + 0.5 * np.sin(x / 3.0 + 2 * np.sin(y / 17.0))
    base = np.array([150, 95, 55]) * (0.7 + 0.3 * grain)[..., None] + rng.normal(0, 8, (size, size, 3))
    return np.clip(base, 0, 255).astype(np.uint8)


def test_textured_background_goes_to_grabcut_and_finds_the_object():
    rgb = _textured()
    y, x = np.mgrid[0:128, 0:128]
    obj = (x - 60) ** 2 / 30 ** 2 + (y - 66) ** 2 / 24 ** 2 <= 1
    rgb[obj] = (235, 235, 240)  # a white cup on the table
    rgb[obj & (y < 60)] = (40, 110, 190)  # with a blue band: two colours, one object
    fg = estimate_foreground(rgb)
    assert _iou(fg, obj) > 0.9
    assert np.array_equal(fg, grabcut_foreground(rgb))  # the border is not a uniform backdrop


def test_uniform_backdrop_keeps_the_backdrop_prior():
    rgb = np.full((80, 80, 3), 236, np.uint8)
    assert not estimate_foreground(rgb).any()  # nothing there: empty, never the whole image
    rgb[20:60, 30:50] = (90, 40, 30)
    assert _iou(estimate_foreground(rgb), np.pad(np.ones((40, 20), bool), ((20, 20), (30, 30)))) > 0.95


def test_empty_estimate_says_how_to_give_a_mask(tmp_path):
    import cv2

    (tmp_path / "src" / "obj").mkdir(parents=True)
    rgb = np.full((48, 48, 3), 230, np.uint8)
    rgb[0, 0] = 0  # not a single colour, but only backdrop
    cv2.imwrite(str(tmp_path / "src" / "obj" / "000.png"), rgb)
    ingest(tmp_path / "src", tmp_path / "ws", progress=False)
    ws = Workspace.open(tmp_path / "ws")
    assert ws.object_record("obj")["views"][0]["mask"] is None
    with pytest.raises(ItemError, match="empty foreground") as err:
        SegmentStage().process(ws, "obj")
    assert "alpha channel" in str(err.value) and "masks/" in str(err.value)
    assert "alpha channel" in MASK_HINT


def _floor_lamp(size=128):
    """Scene depth of a floor lamp seen from above: a base on the floor, a thin stem, and a
    shade that is nearer the camera than (nearly) all of the base and stem, off the floor."""
    shapes = [(1, Solid(Box((0, 0, 0.02), (0.18, 0.18, 0.02)))),  # base
              (2, Solid(Box((0, 0, 0.6), (0.025, 0.025, 0.58)))),  # stem
              (3, Solid(Box((0, 0, 1.25), (0.22, 0.22, 0.12))))]  # shade
    return _cast_scene(shapes, (2.4, 0.0, 2.2), (0, 0, 0.6), 25, size)


def test_scene_depth_keeps_a_part_in_front_that_does_not_stand_on_the_floor():
    """Only what stands on the floor itself can be an occluder: the lamp's shade, in front of
    its stem and base but floating, is part of the lamp (it was dropped: IoU 0.69)."""
    depth, part, K = _floor_lamp()
    assert np.percentile(depth[part == 3], 98) < np.percentile(depth[(part == 1) | (part == 2)], 2)
    rgb = np.random.default_rng(0).integers(60, 200, depth.shape + (3,), dtype=np.uint8)
    fg = estimate_foreground(rgb, depth, K)
    assert (fg & (part == 1)).sum() > 0.9 * (part == 1).sum()
    assert (fg & (part == 3)).sum() > 0.9 * (part == 3).sum()
    assert _iou(fg, part > 0) > 0.85


def test_scene_depth_keeps_the_legs_under_a_table_but_not_an_object_behind_it():
    """A table's rear legs stand on the floor behind most of its top, as another object
    behind it does; they lie under its footprint on the floor, the other object does not
    (the rear legs were dropped: photo corpus tables and stools kept 40-60 % of their legs).
    Legs 1-2 px wide survive (no opening of the depth mask)."""
    legs = [(2, Solid(Box((sx * 0.42, sy * 0.27, 0.35), (0.02, 0.02, 0.35)))) for sx in (-1, 1) for sy in (-1, 1)]
    shapes = [(1, Solid(Box((0, 0, 0.72), (0.5, 0.33, 0.03)))), *legs,
              (3, Solid(Box((-1.4, 0.5, 0.3), (0.2, 0.2, 0.3))))]  # another object, behind
    depth, part, K = _cast_scene(shapes, (2.4, 0.9, 1.7), (0, 0, 0.35), 24, 128)
    assert (part == 3).any() and (part == 2).sum() > 100
    rgb = np.random.default_rng(1).integers(60, 200, depth.shape + (3,), dtype=np.uint8)
    fg = estimate_foreground(rgb, depth, K)
    assert fg[part == 2].mean() > 0.85  # all four legs, the rear ones too
    assert _iou(fg, (part == 1) | (part == 2)) > 0.9
    assert not (fg & (part == 3)).any()


def test_look_at_point_is_where_orbiting_cameras_look():
    from physlabel.segment.geometry import look_at_point

    centre = np.array([0.1, -0.2, 0.5])
    orbit = [look_at(centre + [2 * np.cos(a), 2 * np.sin(a), 1.0], centre) for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)]
    assert np.allclose(look_at_point(orbit), centre, atol=1e-6)
    assert look_at_point(orbit[:1]) is None and look_at_point([None, None]) is None
    # cameras side by side looking the same way (a sweep, not an orbit): no crossing
    sweep = [look_at(np.array([x, -3.0, 1.0]), np.array([x, 0.0, 1.0])) for x in (0.0, 0.5, 1.0)]
    assert look_at_point(sweep) is None
    # one camera turned away from the others' point
    away = look_at(np.array([2.0, 0.0, 1.0]), np.array([4.0, 1.0, 1.0]))
    assert look_at_point(orbit[:3] + [away]) is None


def test_scene_depth_takes_the_object_the_cameras_look_at_not_a_larger_occluder():
    """A slim post that the cameras look at, behind a box standing in front of it that fills
    the image centre more: the centre prior alone takes the box (a floor lamp behind clutter
    in the photo corpus); the point the object's cameras look at picks the post."""
    from physlabel.segment.foreground import depth_foreground
    from physlabel.segment.geometry import world_to_camera

    centre = np.array([0.0, 0.0, 0.5])
    shapes = [(1, Solid(Box((0, 0, 0.5), (0.03, 0.03, 0.5)))),  # the object: a post
              (2, Solid(Box((0.9, 0.12, 0.3), (0.1, 0.12, 0.3))))]  # a box in front of it
    eye = np.array([2.4, 0.0, 1.3])
    depth, part, K = _cast_scene(shapes, eye, centre, 22, 128)
    assert (part == 1).any() and (part == 2).sum() > 2 * (part == 1).sum()
    without = depth_foreground(depth, K)
    assert (without & (part == 2)).sum() > 0.5 * (part == 2).sum()  # the occluder wins the centre
    target = world_to_camera(centre, look_at(eye, centre))
    fg = depth_foreground(depth, K, target=target)
    assert _iou(fg, part == 1) > 0.8 and not (fg & (part == 2)).any()


def test_scene_depth_keeps_a_face_seen_at_a_grazing_angle():
    """A long box seen nearly end-on: its long side changes depth by more than 3 % a pixel,
    evenly, which is a slanted face, not a depth jump (a sofa's side, cut out of the
    foreground before: IoU 0.79)."""
    from physlabel.segment.foreground import depth_foreground

    depth, part, K = _cast_scene([(1, Solid(Box((0, 0, 0.3), (0.9, 0.15, 0.3))))], (3.2, 0.75, 1.0), (0, 0, 0.3), 20, 128)
    assert _iou(depth_foreground(depth, K), part == 1) > 0.97


def test_an_occluding_edge_smoothed_by_upsampling_is_still_a_jump():
    """Depth upsampled with linear interpolation (a sensor registered to a larger colour
    image) turns an occluding edge into even steps: larger than a slanted face's, so still
    cut (without the cap on the step the occluder joined the object: IoU 0)."""
    import cv2

    depth, part, K = _scene(64)
    up = cv2.resize(depth, (192, 192), interpolation=cv2.INTER_LINEAR)
    part = cv2.resize(part.astype(np.uint8), (192, 192), interpolation=cv2.INTER_NEAREST)
    K = np.array(K, float) * [[3, 1, 3], [1, 3, 3], [1, 1, 1]]
    K[:2, 2] += 1.0  # pixel centres: (c + 0.5) * 3 - 0.5
    fg = estimate_foreground(np.full(up.shape + (3,), 128, np.uint8), up, K)
    assert _iou(fg, part == 1) > 0.9 and not (fg & (part == 2)).any()


def test_scene_depth_keeps_a_handle_behind_the_body_within_its_reach_from_the_target():
    """A mug's handle on the far side, seen beside its body: farther than the body's depth
    range allows a piece behind, and off the floor. Within the body's reach from the point
    the cameras look at, it is the object's; without that point it stays out."""
    from physlabel.segment.foreground import depth_foreground
    from physlabel.segment.geometry import world_to_camera

    centre = np.array([0.0, 0.0, 0.35])
    shapes = [(1, Solid(Box((0, 0, 0.35), (0.2, 0.2, 0.35)))),  # the body
              (2, Solid(Box((-0.26, 0.26, 0.4), (0.03, 0.05, 0.08))))]  # the handle, behind and to the side
    eye = np.array([2.4, 0.0, 1.2])
    depth, part, K = _cast_scene(shapes, eye, centre, 20, 128)
    assert (part == 2).sum() > 40
    assert not depth_foreground(depth, K)[part == 2].any()
    fg = depth_foreground(depth, K, target=world_to_camera(centre, look_at(eye, centre)))
    assert fg[part == 2].mean() > 0.9 and fg[part == 1].mean() > 0.98
