import subprocess
import sys
from pathlib import Path

import pytest

from selfsup_depth import __version__
from selfsup_depth.cli import main


def test_version(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"selfsup-depth {__version__}"


def test_help_without_command(capsys):
    assert main([]) == 0
    assert "usage: selfsup-depth" in capsys.readouterr().out


def test_console_script_is_installed():
    script = Path(sys.executable).parent / "selfsup-depth"
    assert script.exists(), f"the console script is missing next to {sys.executable}"
    result = subprocess.run([str(script), "--version"], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == f"selfsup-depth {__version__}"
