import importlib
import subprocess
import sys

import pytest

from any2policy.cli import COMMANDS


def test_top_level_help_lists_every_command():
    out = subprocess.run([sys.executable, "-m", "any2policy.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    for name in COMMANDS:
        assert name in out.stdout


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_subcommand_has_help(name):
    module, _ = COMMANDS[name]
    if importlib.util.find_spec(module) is None:
        pytest.fail(f"command {name!r} points at missing module {module}")
    out = subprocess.run([sys.executable, "-m", "any2policy.cli", name, "--help"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert f"any2policy {name}" in out.stdout


def test_unknown_command_is_a_clear_error():
    out = subprocess.run([sys.executable, "-m", "any2policy.cli", "frobnicate"], capture_output=True, text=True)
    assert out.returncode == 2 and "unknown command" in out.stderr


def test_an_output_path_of_the_wrong_kind_is_a_one_line_error(tmp_path, capsys):
    """`convert --out FILE` and `recipe -o FOLDER` printed a traceback."""
    from _synth_convert import write_rig_mcap

    from any2policy.cli import main

    rec = write_rig_mcap(tmp_path / "a.mcap", seconds=0.3)
    (tmp_path / "afile").write_text("x")
    assert main(["convert", str(rec), "--out", str(tmp_path / "afile"), "-q"]) == 2
    assert main(["recipe", str(rec), "-o", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "afile: --out is a file, not a folder" in err and "-o is a folder" in err and "Traceback" not in err


def test_log_lines_go_to_the_stderr_of_the_moment(monkeypatch):
    """The handler kept the stderr of the first set-up: once that stream was swapped and closed (pytest's
    capture of an earlier test, a notebook cell), every message became a '--- Logging error ---' traceback."""
    import io

    from any2policy.common.log import get_logger, setup_logging

    first = io.StringIO()
    monkeypatch.setattr(sys, "stderr", first)
    setup_logging(0)
    first.close()
    now = io.StringIO()
    monkeypatch.setattr(sys, "stderr", now)
    get_logger("test").info("converting 3 recordings")
    assert now.getvalue() == "any2policy.test: converting 3 recordings\n"
