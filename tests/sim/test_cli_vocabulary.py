"""One override vocabulary on every command: ``--env`` for the scenario, ``--set`` for training; help that says
what each option defaults to and what each method is; a default ``agrl train`` that runs.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from agrl_ros import cli
from agrl_ros.checkpoint import shipped_prior_path
from agrl_ros.hyperparams import METHODS


def parse(name: str, *argv: str):
    return cli.parser_for(cli._load("agrl_ros.commands", name), "", name).parse_args(list(argv))


@pytest.mark.parametrize("name", ["train", "eval", "sim", "demo", "fleet", "sweep", "prior", "report"])
def test_every_command_takes_env_and_repeats_it(name: str) -> None:
    positional = {"sweep": ["g.toml"], "report": ["runs"], "prior": ["--checkpoint", "c", "--out", "p"]}
    required = {"train": ["--out", "x"]}
    args = parse(name, *positional.get(name, []), *required.get(name, []), "--env", "a=1", "--env", "b=2", "c=3")
    assert args.env[-3:] == ["a=1", "b=2", "c=3"]


@pytest.mark.parametrize("name", ["train", "fleet", "sweep"])
def test_commands_that_train_take_set(name: str) -> None:
    positional = {"sweep": ["g.toml"], "train": ["--out", "x"]}.get(name, [])
    assert parse(name, *positional, "--set", "lr=0.001", "--set", "batch_size=8").set == ["lr=0.001", "batch_size=8"]


def test_old_spellings_still_work_with_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert parse("sim", "--set", "duration=5").env == ["duration=5"]
    assert "--set is deprecated, use --env" in capsys.readouterr().err
    assert parse("fleet", "--agent", "lr=0.001").set == ["lr=0.001"]
    assert "--agent is deprecated, use --set" in capsys.readouterr().err


def test_help_shows_defaults_methods_and_seed(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        parse("eval", "--help")
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: 20)" in text and "(default: road_engine=fast)" in text
    for name in ("train", "fleet"):
        with pytest.raises(SystemExit):
            parse(name, "--help")
        text = capsys.readouterr().out
        assert "--seed SEED" in text and "seed of the run" in " ".join(text.split())
        rows = {line.split()[0]: line for line in text.splitlines() if line.startswith("  ") and "  " in line[2:]}
        for method, spec in METHODS.items():
            assert method in rows and spec.label in rows[method], (name, method)


@pytest.mark.processes
def test_default_train_runs_from_the_shipped_prior_and_warns_of_no_updates(tmp_path: Path) -> None:
    argv = ["train", "--scenario", "lane-change", "--out", str(tmp_path / "r"), "--episodes", "1", "--max-steps", "5"]
    result = subprocess.run(
        [sys.executable, "-m", "agrl_ros.cli", *argv, "--no-progress", "--env", "duration=5"],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert result.returncode == 0, result.stderr
    assert f"starts from the shipped prior {shipped_prior_path('lane-change')}" in result.stderr
    assert "ended with 0 updates (5 decisions; updates start once the buffer holds 256)" in result.stderr
    assert json.loads((tmp_path / "r" / "run.json").read_text())["prior"] == str(shipped_prior_path("lane-change"))


@pytest.mark.parametrize("name", cli._names("agrl_ros.commands"))
def test_every_option_with_a_default_shows_it(name: str) -> None:
    parser = cli.parser_for(cli._load("agrl_ros.commands", name), "", name)
    text = " ".join(parser.format_help().split())
    for action in parser._actions:
        if action.option_strings and action.default not in (None, False, [], "", "==SUPPRESS==") and action.help:
            shown = " ".join(map(str, action.default)) if isinstance(action.default, list) else str(action.default)
            assert f"(default: {shown})" in text, (name, action.option_strings)
            assert not re.search(r"\(default [^:]", action.help), (
                name,
                action.option_strings,
                "says its default twice",
            )
        if action.option_strings and action.dest != "help":
            assert action.help, (name, action.option_strings)  # without help argparse prints no default either
