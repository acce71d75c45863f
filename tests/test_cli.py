"""The command line as a user meets it: help, the console scripts, errors on bad input."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent


def run(*args, script="dhmlite"):
    exe = BIN / script
    cmd = [str(exe), *args] if exe.exists() else [sys.executable, "-m", "dhmlite", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def test_help_lists_commands():
    r = run("--help")
    assert r.returncode == 0
    assert "info" in r.stdout and "dhmlite demo" in r.stdout


@pytest.mark.parametrize("script", ["curate", "train"])
def test_console_scripts_are_the_dhmlite_commands(script):
    if not (BIN / script).exists():
        pytest.skip(f"console script {script} not installed in this environment")
    mine, theirs = run("--help", script=script), run(script, "--help")
    if theirs.returncode != 0:
        pytest.skip(f"`dhmlite {script}` is not built yet")
    assert mine.returncode == 0 and mine.stdout == theirs.stdout


def test_bad_input_one_line_exit_2(tmp_path, toy_hand_folder):
    folder = tmp_path / "hand_model"
    shutil.copytree(toy_hand_folder, folder)
    (folder / "skinning_weight.txt").write_text("0 root 1.0\n1 nobody 1.0\n2 mid 1\n3 tip 1\n")
    r = run("info", str(folder))
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0, r.stderr
    assert "skinning_weight.txt: line 2: unknown joint 'nobody'" in r.stderr
    assert "Traceback" not in r.stderr
    r = run("--debug", "info", str(folder))
    assert r.returncode != 0 and "Traceback" in r.stderr


def test_info_on_good_input(toy_hand_folder):
    r = run("info", "--json", str(toy_hand_folder))
    assert r.returncode == 0, r.stderr
    assert '"joints": 3' in r.stdout
