"""Files named in a workspace's records resolve inside their object's folder, also when the
workspace is reached through a link (object_file resolves object folders below the
workspace's resolved root rather than from /)."""
import os

import pytest

from physlabel.errors import ItemError
from physlabel.material_table import load_table
from physlabel.workspace import Workspace


@pytest.fixture
def linked_ws(tmp_path):
    real = tmp_path / "real"
    ws = Workspace.create(real, info={}, table=load_table())
    for name in ("a", "b"):
        (real / "objects" / name / "views").mkdir(parents=True)
        (real / "objects" / name / "views" / "000.png").write_bytes(name.encode())
    os.symlink(real, tmp_path / "link")
    return Workspace.open(tmp_path / "link"), real


def test_plain_file_resolves_inside_the_real_object_folder(linked_ws):
    ws, real = linked_ws
    path = ws.object_file("a", "views/000.png")
    assert path == (real / "objects" / "a" / "views" / "000.png").resolve()
    assert path.read_bytes() == b"a"


@pytest.mark.parametrize("relative", ["../b/views/000.png", "views/../../b/views/000.png", "/etc/passwd"])
def test_paths_out_of_the_object_folder_are_refused(linked_ws, relative):
    ws, _ = linked_ws
    with pytest.raises(ItemError):
        ws.object_file("a", relative)


def test_a_link_to_another_objects_file_is_refused(linked_ws):
    ws, real = linked_ws
    os.symlink(real / "objects" / "b" / "views" / "000.png", real / "objects" / "a" / "views" / "001.png")
    with pytest.raises(ItemError, match="escapes its folder"):
        ws.object_file("a", "views/001.png")


def test_a_link_inside_the_object_folder_is_followed(linked_ws):
    ws, real = linked_ws
    os.symlink("000.png", real / "objects" / "a" / "views" / "002.png")
    assert ws.object_file("a", "views/002.png").read_bytes() == b"a"
