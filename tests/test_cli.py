import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from physlabel.cli.main import cli

ROOT = Path(__file__).resolve().parents[1]


def test_every_command_has_help(cli_run):
    assert cli.commands, "no commands registered"
    for name in cli.commands:
        result = cli_run(name, "--help")
        assert "Usage:" in result.output and len(result.output.splitlines()) > 3, name


def test_console_entry_point_and_one_line_errors(tmp_path):
    exe = Path(sys.executable).with_name("physlabel")
    result = subprocess.run([str(exe), "rasterize", str(tmp_path / "missing")], capture_output=True, text=True, cwd=tmp_path)
    assert result.returncode == 2
    assert result.stderr.strip().startswith("physlabel: error:") and "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_wheel_carries_materials_prompts_and_cli(tmp_path):
    import shutil

    # build from a copy: setuptools writes build/ into the source tree
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".venv", ".git", "build", "*.egg-info", "__pycache__"))
    out = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                          "-w", str(tmp_path), str(src)], capture_output=True, text=True)
    if out.returncode != 0:
        pytest.fail(out.stderr[-2000:])
    wheel = next(tmp_path.glob("physlabel-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    for needed in ("physlabel/materials/materials.toml", "physlabel/materials/README.md",
                   "physlabel/prompts/README.md", "physlabel/cli/main.py", "physlabel/shards.py"):
        assert needed in names, needed


def test_installed_package_works_from_any_directory(tmp_path):
    code = "from physlabel.material_table import load_table; print(len(load_table()))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert out.stdout.strip() == "12", out.stderr
