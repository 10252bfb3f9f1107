"""Id maps: the histogram that lists their ids agrees with np.unique for every stored
dtype, with and without a mask, and the label PNG round-trips them."""
from __future__ import annotations

import numpy as np
import pytest

from physlabel.imageio import ids_in, read_label_png, write_label_png


@pytest.mark.parametrize("dtype, top", [(np.uint8, 255), (np.uint16, 4000), (np.int32, 70000)])
def test_ids_in_lists_what_np_unique_lists(dtype, top):
    rng = np.random.default_rng(int(top))
    ids = np.zeros((97, 131), dtype)
    for value in rng.choice(np.arange(1, top + 1), 9, replace=False):
        y, x = rng.integers(0, 90, 2)
        ids[y:y + 7, x:x + 11] = value
    ids[0, 0] = top  # the largest id the dtype is given here
    mask = rng.random(ids.shape) < 0.5
    assert ids_in(ids) == np.unique(ids).tolist()
    assert ids_in(ids, mask) == np.unique(ids[mask]).tolist()
    assert ids_in(ids, np.zeros(ids.shape, bool)) == []


def test_negative_ids_are_refused():
    with pytest.raises(ValueError):
        ids_in(np.array([[0, -3]], np.int32))


def test_the_label_png_keeps_the_ids_and_their_dtype(tmp_path):
    ids = np.zeros((40, 50), np.int32)
    ids[5:20, 5:30], ids[25:, 10:] = 3, 300
    path = tmp_path / "ids.png"
    path.write_bytes(write_label_png(ids))
    assert (read_label_png(path) == ids).all()
    assert read_label_png(path, stored_dtype=True).dtype == np.uint16


@pytest.mark.parametrize("top", [200, 3000])
def test_another_decoder_reads_the_label_png_as_written(top):
    """Pillow, a decoder other than the OpenCV that wrote it, reads the same ids; a map
    below 256 ids is the plain 8-bit greyscale PNG rasterize reuses as the index PNG."""
    import io

    from PIL import Image

    from physlabel.imageio import is_plain_8bit_png

    rng = np.random.default_rng(top)
    ids = np.zeros((120, 90), np.int32)
    for value in rng.choice(np.arange(1, top + 1), 12, replace=False):
        y, x = rng.integers(0, 110, 2)
        ids[y:y + 15, x:x + 9] = value
    data = write_label_png(ids)
    assert (np.asarray(Image.open(io.BytesIO(data))).astype(np.int32) == ids).all()
    assert is_plain_8bit_png(data) == (ids.max() < 256)
