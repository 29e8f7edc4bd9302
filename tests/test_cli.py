"""The `hanoiworld` command, run as a user would (subprocess)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

COMMANDS = ("train", "evaluate", "pretrain-encoder", "convert-vjepa2")


def hanoiworld(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "hanoiworld_jax.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def test_cli__help_lists_every_subcommand():
    result = hanoiworld("--help")
    assert result.returncode == 0, result.stderr
    for name in COMMANDS:
        assert name in result.stdout


@pytest.mark.parametrize("command", COMMANDS)
def test_cli__subcommand_help_documents_options(command):
    result = hanoiworld(command, "--help")
    assert result.returncode == 0, result.stderr
    assert "--" in result.stdout and "default" in result.stdout


def test_cli__evaluate_runs_and_writes_tables(tmp_path):
    out = tmp_path / "eval"
    result = hanoiworld(
        "evaluate",
        "--task",
        "merge-fast",
        "--policy",
        "slower",
        "--episodes",
        "2",
        "--seed",
        "3",
        "--out",
        str(out),
    )
    assert result.returncode == 0, result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == 2 and summary["seeds"] == [3, 4]
    assert "merge-fast" in result.stdout and "±" in result.stdout


def test_cli__evaluate_twice_gives_identical_records(tmp_path):
    for name in ("a", "b"):
        result = hanoiworld(
            "evaluate",
            "--task",
            "highway-fast",
            "--policy",
            "random",
            "--episodes",
            "2",
            "--out",
            str(tmp_path / name),
        )
        assert result.returncode == 0, result.stderr
    a = (tmp_path / "a" / "episodes.jsonl").read_text()
    assert a == (tmp_path / "b" / "episodes.jsonl").read_text()


@pytest.mark.parametrize(
    "args, message",
    [
        (("evaluate", "--task", "moon"), "unknown task"),
        (("evaluate", "--task", "merge", "--policy", "teleport"), "teleport"),
        (("evaluate", "--task", "merge", "--episodes", "0"), "episodes"),
        (("evaluate", "--task", "merge", "--action", "continuous"), "continuous"),
        (("train", "--task", "moon", "--preset", "debug"), "unknown task"),
        (("train", "--preset", "debug", "--encoder", "/nonexistent/bundle"), "does not exist"),
        (("train", "--agent", "vqvae", "--action", "continuous"), "discrete actions only"),
        (("train", "--preset", "debug", "--terminal-fraction", "1.5"), "terminal_fraction"),
        (("convert-vjepa2", "/nonexistent.pt", "/tmp/out-never"), "nonexistent"),
    ],
)
def test_cli__bad_input_gives_one_clear_error(args, message):
    result = hanoiworld(*args)
    assert result.returncode == 2, (result.stdout, result.stderr)
    assert "Traceback" not in result.stderr
    # Our own errors print "error: ..."; tyro reports a bad value during parsing in a box.
    assert "error" in result.stderr.lower() and message in result.stderr.lower()
