"""The parsers of ``svll eval`` and ``svll prefs build`` take their defaults from the one schema of each setting."""

from __future__ import annotations

import argparse

import pytest

from svll.cli import build_parser
from svll.config import EvalConfig, PrefsConfig


def _leaf(parser: argparse.ArgumentParser, *path: str) -> argparse.ArgumentParser:
    for name in path:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[name]
    return parser


@pytest.mark.parametrize(("path", "schema"), [(("eval",), EvalConfig), (("prefs", "build"), PrefsConfig)])
def test_every_schema_flag_has_the_schema_default(path: tuple[str, ...], schema: type) -> None:
    parser = _leaf(build_parser(), *path)
    flags = {a.dest: a for a in parser._actions}
    # every setting of the schema is a flag (the eval parser spells step_limits as repeated --step-limit)
    assert set(schema.model_fields) <= set(flags), set(schema.model_fields) - set(flags)
    for name in schema.model_fields:
        info = schema.model_fields[name]
        if info.is_required():
            assert flags[name].required, name
        elif name != "step_limits":
            assert flags[name].default == info.get_default(call_default_factory=True), name


def test_prefs_defaults_are_the_pipelines() -> None:
    from svll.config.pipeline import PipelineConfig

    prefs = PipelineConfig(output_dir="x").prefs
    assert PrefsConfig(**prefs.model_dump(exclude={"rounds"})) == PrefsConfig() and prefs.rounds == 0
    assert (PrefsConfig().target_pairs, PrefsConfig().counterfactual) == (400, True)


def test_prefs_refuse_the_test_split(capsys: pytest.CaptureFixture[str]) -> None:
    from svll.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["prefs", "build", "--policy", "expert", "--split", "test", "--out", "unused"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--split" in err and "never trained on" in err
    with pytest.raises(ValueError, match="split"):
        PrefsConfig(split="test")


def test_bad_eval_setting_is_one_config_line(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    from svll.cli import main

    assert main(["eval", "--policy", "random", "--perturb-rate", "2", "--out", str(tmp_path / "r.json")]) == 2
    err = capsys.readouterr().err
    assert "svll eval: key 'perturb_rate'" in err and "Traceback" not in err
