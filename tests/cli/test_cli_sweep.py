"""Guarantee 2, no traceback for input: the generated sweep of bad values over every ``svll`` subcommand
(``scripts/cli_sweep.py``) -- every case exits 2 with one line naming what is wrong."""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _load_sweep():
    spec = importlib.util.spec_from_file_location("cli_sweep", REPO / "scripts" / "cli_sweep.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["cli_sweep"] = module
    spec.loader.exec_module(module)
    return module


cli_sweep = _load_sweep()


def test_every_bad_value_of_every_subcommand_is_one_line_and_status_2(tmp_path, tiny_model_dir, capsys):
    before = sorted(p.name for p in REPO.iterdir())
    n, failed = cli_sweep.sweep(tmp_path / "sweep", tiny=tiny_model_dir)
    assert sorted(p.name for p in REPO.iterdir()) == before  # the cases write only into their scratch folder
    report = "\n".join(f"{o.case}\n    {o.problem}: {o.stderr.strip()[-400:]}" for o in failed)
    with capsys.disabled():
        print(f"\ncli sweep: {n} cases tried, {n - len(failed)} exit 2 with one line naming the problem")
    assert not failed, f"{len(failed)} of {n} cases fail:\n{report}"
    assert n > 600  # every leaf command, with every option swept


def test_the_sweep_covers_every_leaf_command_and_option(tmp_path, tiny_model_dir):
    from svll.cli import build_parser

    files = cli_sweep.Files.make(tmp_path / "f", tiny_model_dir)
    cases = cli_sweep.all_cases(files)
    swept = {(c.command, c.dest) for c in cases}
    for path, parser in cli_sweep.leaves(build_parser()):
        command = " ".join(path)
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction) or action.dest == "debug":
                continue
            assert (command, action.dest) in swept, (command, action.dest)


def test_an_unclassified_text_option_stops_the_sweep(tmp_path, tiny_model_dir, monkeypatch):
    files = cli_sweep.Files.make(tmp_path / "f", tiny_model_dir)
    parser = argparse.ArgumentParser()
    parser.add_argument("--something-new", help="free text nobody has classified")
    monkeypatch.setattr(cli_sweep, "baseline", lambda command, f: [])
    with pytest.raises(SystemExit, match="classify eval --something-new"):
        list(cli_sweep.option_cases("eval", parser, files))


def test_a_traceback_or_a_second_line_fails_a_case(monkeypatch):
    from svll.cli import tools

    def crash(args):
        raise ValueError("a library bug")

    monkeypatch.setattr(tools, "_sim_show", crash)
    case = cli_sweep.Case("sim show", "seed", "demo", ["sim", "show", "--seed", "0", "--out", "unused.png"], ["--seed"])
    outcome = cli_sweep.run_case(case)
    assert outcome.status == "uncaught ValueError" and outcome.problem == "exit status uncaught ValueError"
    two_lines = cli_sweep.Outcome(case, 2, "svll: error: --seed is bad\nand a second line\n")
    assert two_lines.problem == "2 lines on stderr"
    unnamed = cli_sweep.Outcome(case, 2, "svll: error: something is wrong\n")
    assert unnamed.problem.startswith("the line names none of")


def test_serve_port_out_of_range_is_one_line(capsys):
    from svll.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["serve", "--policy", "random", "--port", "99999"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--port" in err and "0 to 65535" in err and "Traceback" not in err
