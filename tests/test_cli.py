"""The command-line frame: usage errors exit 2 with one message, every command has --help."""

import subprocess
import sys

import pytest

from cosim import __version__
from cosim.cli import COMMANDS, build_parser, main


def test_no_command_prints_help_and_exits_2(capsys):
    assert main([]) == 2
    assert "usage: cosim" in capsys.readouterr().err


def test_unknown_command_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as info:
        main(["no-such-command"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "cosim: error:" in err and "no-such-command" in err


def test_version(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert __version__ in capsys.readouterr().out


@pytest.mark.parametrize("words", [words for words, _ in COMMANDS] or [()])
def test_every_command_has_help(words, capsys):
    build_parser()  # every registered module imports and configures its parser
    with pytest.raises(SystemExit) as info:
        main([*words, "--help"])
    assert info.value.code == 0
    assert "usage: cosim" in capsys.readouterr().out


def test_console_script_runs_as_module():
    done = subprocess.run(
        [sys.executable, "-m", "cosim.cli", "--version"], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0 and __version__ in done.stdout
