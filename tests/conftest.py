import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

sys.path.insert(0, str(Path(__file__).parent))


@pytest.fixture
def cli_run():
    """Invoke the physlabel CLI in-process through main() (so UserError handling is real)."""
    from physlabel.cli.main import cli

    def run(*args, ok=True):
        result = CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=True)
        if ok and result.exit_code != 0:
            raise AssertionError(f"physlabel {' '.join(map(str, args))} failed ({result.exit_code}):\n{result.output}\n{result.exception!r}")
        return result
    return run
