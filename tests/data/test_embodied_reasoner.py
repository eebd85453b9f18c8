"""Tests of svll.data.embodied_reasoner on hand-written records and the shipped sample."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
from pathlib import Path
from typing import Any

import pytest
from PIL import Image

from svll.actions import parse_action
from svll.cli import main as cli_main
from svll.data.embodied_reasoner import (
    INVALID_ACTION_PROMPT,
    read_embodied_reasoner,
    read_embodied_reasoner_tasks,
)
from svll.data.records import Step
from svll.data.validate import validate_file
from svll.errors import DataError

REPO = Path(__file__).resolve().parents[2]
ASSETS = REPO / "tests" / "assets"


def _user(text: str, n_images: int = 1) -> dict[str, str]:
    return {"role": "user", "content": "<image>" * n_images + text}


def _asst(thought: str, action: str) -> dict[str, str]:
    return {"role": "assistant", "content": f"{thought}<DecisionMaking>{action}</DecisionMaking>"}


def _feedback(action: str) -> dict[str, str]:
    return {"role": "user", "content": f'<|feedback|>Action: "{action}" is illegal.'}


def _record() -> dict[str, Any]:
    """Observe (3 images), a failed pickup, put X and put in X, odd case and spacing."""
    return {
        "messages": [
            {"role": "system", "content": "You are a robot in given room."},
            _user('This is your view.\nTask: "Put the Apple in the Fridge."\nAvailable_Actions: ...'),
            _asst("Let me look around first.", "observe"),
            _user('After executing your previous "observe", you get these images.', 3),
            _asst("I will try to grab the apple.", "pickup Apple"),
            _feedback("pickup Apple"),
            _asst("  I should go to the counter first.  ", "Navigate To   countertop"),
            _user("new image"),
            _asst("", "pickup  Apple"),
            _user("new image"),
            _asst("Now the fridge.", "navigate to Fridge"),
            _user("new image"),
            _asst("Open it.", "open fridge"),
            _user("new image"),
            _asst("Put it in.", "put Fridge"),
            _user("new image"),
            _asst("Close and put again, just in case.", "put in Fridge"),
            _user("new image"),
            _asst("Done.", "END"),
        ],
        "images": [f"img/{i}.png" for i in range(10)],
    }


def _png(path: Path) -> None:
    Image.new("RGB", (4, 4), (200, 10, 10)).save(path)


def _write(tmp: Path, records: list[Any], n_images: int = 12) -> Path:
    (tmp / "img").mkdir(exist_ok=True)
    for i in range(n_images):
        _png(tmp / "img" / f"{i}.png")
    path = tmp / "train.json"
    path.write_text(json.dumps(records))
    return path


def test_hand_written_record(tmp_path: Path) -> None:
    res = read_embodied_reasoner(_write(tmp_path, [_record()]))
    assert (res.n_records, res.n_skipped, res.n_failed_actions, res.errors) == (1, 0, 1, [])
    actions = [s.action for s in res.steps]
    assert actions == [
        "Observe()", "Navigate(CounterTop)", "Pick(Apple)", "Navigate(Fridge)", "Open(Fridge)",
        "Place(Fridge)", "Place(Fridge)", "TaskCompleted()",
    ]
    img = lambda i: str((tmp_path / "img" / f"{i}.png").resolve())  # noqa: E731
    first, after_observe, after_nav = res.steps[0], res.steps[1], res.steps[2]
    assert first.images == [img(0)]
    # The failed pickup is not a step; the next step still sees the three observe frames.
    assert after_observe.images == [img(1), img(2), img(3)]
    assert after_nav.images == [img(4)]
    assert res.steps[-1].images == [img(9)]
    # History: canonical actions of the previous successful steps only.
    assert after_nav.history == ["Observe()", "Navigate(CounterTop)"]
    assert all("Pick(Apple)" not in s.history for s in res.steps[:3])
    assert res.steps[-1].history == actions[:-1]
    assert [s.step for s in res.steps] == list(range(8))
    assert {s.task for s in res.steps} == {"Put the Apple in the Fridge."}
    assert {s.episode_id for s in res.steps} == {"0"}
    assert first.thought == "Let me look around first."
    assert after_observe.thought == "I should go to the counter first."
    assert res.steps[2].thought is None
    assert first.meta == {"source": "embodied-reasoner", "record": 0}


def test_id_field_and_task_fallback(tmp_path: Path) -> None:
    rec = _record()
    rec["id"] = 77
    rec["messages"][1] = _user("Task: find the apple\nmore text")
    res = read_embodied_reasoner(_write(tmp_path, [rec]))
    assert {s.episode_id for s in res.steps} == {"77"}
    assert res.steps[0].task == "find the apple"


def _bad(mutate) -> dict[str, Any]:
    rec = _record()
    mutate(rec)
    return rec


BAD = {
    "too_few_images": (lambda r: r["images"].pop(), "messages[17].content", "mismatch"),
    "too_many_images": (lambda r: r["images"].append("img/10.png"), "images", "mismatch"),
    "unknown_verb": (lambda r: r["messages"].__setitem__(10, _asst("", "fly to Fridge")), "messages[10].content", "fly"),
    "unknown_object": (lambda r: r["messages"].__setitem__(10, _asst("", "navigate to Spaceship")), "messages[10].content", "unknown object"),
    "no_decision": (lambda r: r["messages"].__setitem__(10, {"role": "assistant", "content": "hmm"}), "messages[10].content", "DecisionMaking"),
    "non_string_content": (lambda r: r["messages"][4].__setitem__("content", ["x"]), "messages[4].content", "string"),
    "empty": (lambda r: r.__setitem__("messages", []), "messages", "empty"),
    "path_escape": (lambda r: r["images"].__setitem__(2, "../outside.png"), "images[2]", "escapes"),
    "missing_image": (lambda r: r["images"].__setitem__(2, "img/404.png"), "images[2]", "missing"),
    "no_task": (lambda r: r["messages"].__setitem__(1, _user("no task here")), "messages[1].content", "Task"),
    "bad_role": (lambda r: r["messages"][2].__setitem__("role", "robot"), "messages[2].role", "role"),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_record_rejected_by_index_and_field(tmp_path: Path, name: str) -> None:
    mutate, field, reason = BAD[name]
    _png(tmp_path / "outside.png")
    path = _write(tmp_path, [_record(), _bad(mutate)])
    with pytest.raises(DataError, match=reason) as ei:
        read_embodied_reasoner(path)
    assert (ei.value.file, ei.value.record, ei.value.field) == (str(path), 1, field)


def test_skip_mode_counts_and_reports(tmp_path: Path) -> None:
    recs = [_record(), _bad(BAD["unknown_object"][0]), _record(), "not a record"]
    res = read_embodied_reasoner(_write(tmp_path, recs), on_error="skip")
    assert (res.n_records, res.n_skipped, res.n_failed_actions) == (4, 2, 2)
    assert len(res.steps) == 16
    assert [e.record for e in res.errors] == [1, 3]
    assert sorted({s.episode_id for s in res.steps}) == ["0", "2"]


def test_image_root_and_check_images(tmp_path: Path) -> None:
    path = tmp_path / "train.json"
    path.write_text(json.dumps([_record()]))
    with pytest.raises(DataError, match="missing image"):
        read_embodied_reasoner(path)
    res = read_embodied_reasoner(path, check_images=False)
    assert res.steps[0].images == [str((tmp_path / "img/0.png").resolve())]
    other = tmp_path / "elsewhere"
    _write(other.mkdir() or other, [])
    res = read_embodied_reasoner(path, image_root=other)
    assert res.steps[0].images == [str((other / "img/0.png").resolve())]


def test_malformed_json_and_top_level(tmp_path: Path) -> None:
    path = tmp_path / "train.json"
    path.write_text('[{"messages": ')
    with pytest.raises(DataError, match="malformed JSON") as ei:
        read_embodied_reasoner(path)
    assert ei.value.file == str(path)
    path.write_text('{"records": []}')
    with pytest.raises(DataError, match="JSON list"):
        read_embodied_reasoner(path)
    # An object with "messages" is one evaluator result.json: record 0.
    path.write_text('{"messages": []}')
    with pytest.raises(DataError, match="empty conversation") as ei:
        read_embodied_reasoner(path)
    assert (ei.value.record, ei.value.field) == (0, "messages")


def test_sample_file_converts() -> None:
    res = read_embodied_reasoner(ASSETS / "er_sample" / "train.json")
    assert res.n_skipped == 0 and res.errors == []
    assert 40 <= res.n_records <= 60
    assert res.n_failed_actions > 0
    assert len({s.episode_id for s in res.steps}) == res.n_records
    verbs = {s.action.split("(")[0] for s in res.steps}
    assert {"Navigate", "Pick", "Place", "Open", "Observe", "Toggle", "TaskCompleted"} <= verbs
    assert any(len(s.images) == 3 for s in res.steps)
    for s in res.steps:
        assert all(Path(p).is_file() for p in s.images)
    ends = [s for s in res.steps if s.action == "TaskCompleted()"]
    assert len(ends) == res.n_records


def test_test_tasks_file() -> None:
    specs = read_embodied_reasoner_tasks(ASSETS / "er_test_tasks.json")
    assert len(specs) == 3
    a, b, c = specs
    assert (a.scene, a.task_type, a.query) == (
        "FloorPlan1", "single_search", "Could you help me look for the CreditCard in the room?")
    assert a.expert_actions == ["Navigate(CounterTop)", "TaskCompleted()"]
    assert a.extra["identity"] == 1 and "task_metadata" in a.extra
    assert b.expert_actions == ["Navigate(Fridge)", "Open(Fridge)", "Pick(Egg)", "TaskCompleted()"]
    # Strings are accepted; an action outside our vocabulary is kept as found.
    assert c.expert_actions == [
        "Navigate(SideTable)", "Pick(KeyChain)", "Navigate(Drawer)", "Open(Drawer)",
        "Place(Drawer)", "Close(Drawer)", "slice Apple", "TaskCompleted()",
    ]


def test_test_tasks_errors(tmp_path: Path) -> None:
    path = tmp_path / "t.json"
    path.write_text(json.dumps([{"scene": "FloorPlan1", "tasktype": "x", "taskquery": "q"},
                                {"scene": "FloorPlan1", "taskquery": "q"}]))
    with pytest.raises(DataError) as ei:
        read_embodied_reasoner_tasks(path)
    assert (ei.value.record, ei.value.field) == (1, "tasktype")
    path.write_text(json.dumps([{"scene": "F", "tasktype": "x", "taskquery": "q",
                                 "task_metadata": {"actions": [3]}}]))
    with pytest.raises(DataError) as ei:
        read_embodied_reasoner_tasks(path)
    assert ei.value.field == "task_metadata.actions[0]"


# --- Embodied-Reasoner's evaluator transcripts -------------------------------------------------------
# tests/assets/er_transcripts (scripts/make_er_transcripts.py): five records built from the evaluator's
# templates. What each must give follows from evaluate.py's rules, worked out turn by turn below.

TRANSCRIPTS = ASSETS / "er_transcripts" / "transcripts.json"
MIXED = ASSETS / "er_transcripts" / "mixed.json"
ER_DIR = Path(os.environ.get("SVLL_ER_DIR", Path(__file__).resolve().parents[2] / ".." / "shared" / "er"))


def test_transcripts_convert_with_er_rules() -> None:
    res = read_embodied_reasoner(TRANSCRIPTS, on_error="skip")
    by_record: dict[str, list[Step]] = {}
    for s in res.steps:
        by_record.setdefault(s.episode_id, []).append(s)
    # Record 0: kitchen counter -> echo CounterTop (differs); pickup Apple -> <|feedback|> (failed);
    # move forward; pickup Apple; shelf24 -> echo Shelf (differs); put Shelf; end (a step).
    r0 = by_record["put_apple_on_shelf"]
    assert [s.action for s in r0] == [
        "Navigate(CounterTop)", "MoveForward()", "Pick(Apple)", "Navigate(Shelf)", "Place(Shelf)", "TaskCompleted()"]
    # The failed pickup is in no history; move forward sees the CounterTop frame (the feedback turn has none).
    assert r0[2].history == ["Navigate(CounterTop)", "MoveForward()"]
    assert [Path(s.images[0]).name for s in r0[:2]] == ["put_apple_on_shelf_0.png", "put_apple_on_shelf_1.png"]
    # Record 1: no <DecisionMaking> -> illegal-action prompt (failed); observe; navigate to Fridge;
    # "the egg" -> <|feedback|> (failed); open Fridge; pickup Egg never answered (not a step).
    assert [s.action for s in by_record["pick_egg_from_fridge"]] == ["Observe()", "Navigate(Fridge)", "Open(Fridge)"]
    # Record 2: no echo after "pickup the red apple": the matcher finds Apple among the room objects
    # [CounterTop (echo), Apple (feedback text), DiningTable (echo)]; the dining table echo differs.
    r2 = by_record["find_apple_on_table"]
    assert [s.action for s in r2] == ["Navigate(CounterTop)", "Navigate(DiningTable)", "Pick(Apple)", "TaskCompleted()"]
    assert r2[3].history == ["Navigate(CounterTop)", "Navigate(DiningTable)", "Pick(Apple)"]
    # Record 4: clean.
    assert [s.action for s in by_record["open_the_drawer"]] == [
        "Observe()", "Navigate(Drawer)", "Open(Drawer)", "TaskCompleted()"]
    # Record 3: "the spaceship", no echo, room objects [CounterTop]: an error naming record and turn.
    assert "find_the_mug" not in by_record
    assert [(e.record, e.field) for e in res.errors] == [(3, "messages[4].content")]
    assert "spaceship" in res.errors[0].reason and "CounterTop" in res.errors[0].reason
    # Totals: 6 + 3 + 4 + 4 = 17 steps; failed 1 + 2 + 1 = 4 (1 illegal, 3 feedback);
    # 1 unanswered (record 1); echoes differing 2 + 0 + 1 = 3; 1 object matched (record 2).
    assert (res.n_records, res.n_skipped, len(res.steps)) == (5, 1, 17)
    assert (res.n_failed_actions, res.n_illegal_actions, res.n_feedback_actions) == (4, 1, 3)
    assert (res.n_unanswered, res.n_echo_differs, res.n_matched_objects) == (1, 3, 1)
    with pytest.raises(DataError) as ei:
        read_embodied_reasoner(TRANSCRIPTS)
    assert (ei.value.record, ei.value.field) == (3, "messages[4].content")


def test_transcripts_cli_report_the_counts(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    counts = ("4 failed actions (3 <|feedback|>, 1 illegal-action prompts), 0 episodes with no executed action, "
              "3 echoed actions differing from the assistant's text, 1 unanswered last turns, "
              "1 objects resolved by the matcher")
    out = tmp_path / "s.jsonl"
    rc = cli_main(["data", "convert", "--format", "embodied-reasoner", str(TRANSCRIPTS), "--out", str(out),
                   "--on-error", "skip"])
    captured = capsys.readouterr()
    assert rc == 0
    assert f"5 records -> 17 steps in {out}; {counts}; 1 records skipped" in captured.out
    assert "record 3" in captured.err and "Traceback" not in captured.err
    assert len(out.read_text().splitlines()) == 17
    rc = cli_main(["data", "validate", str(TRANSCRIPTS)])
    captured = capsys.readouterr()
    assert rc == 2
    assert "5 records, 1 bad; 18 images, 0 unreadable; 17 steps; " + counts in captured.out
    assert captured.err.count("record 3, field 'messages[4].content'") == 1


def _transcript_script() -> Any:
    """scripts/make_er_transcripts.py, which writes tests/assets/er_transcripts."""
    spec = importlib.util.spec_from_file_location("make_er_transcripts", REPO / "scripts" / "make_er_transcripts.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    return script


def test_transcript_fixture_follows_er_templates() -> None:
    prompt = ER_DIR / "er_code" / "evaluate" / "prompt.py"
    if not prompt.is_file():
        pytest.skip(f"Embodied-Reasoner's evaluator is not at {ER_DIR} (set SVLL_ER_DIR)")
    er: dict[str, Any] = {}
    exec(compile(prompt.read_text(), str(prompt), "exec"), er)  # string constants only
    assert er["INVALID_ACTION_PROMPT"] == INVALID_ACTION_PROMPT
    script = _transcript_script()
    for name in ("EMBODIED_SYSTEM_PROMPT", "TASK_PREFIX_PUT", "USER_IMAGE_PREFIX", "USER_IMAGE_PREFIX_ERROR",
                 "USER_IMAGE_PREFIX_MOVE_FORWARD", "INVALID_ACTION_PROMPT"):
        assert getattr(script, name) == er[name], name
    # The shipped files are what the script writes.
    assert json.loads(TRANSCRIPTS.read_text()) == [e.record() for e in script.episodes()]
    assert json.loads(MIXED.read_text()) == [e.record() for e in script.mixed_episodes()]


def _transcript(*turns: dict[str, str]) -> dict[str, Any]:
    """A system turn, the first user turn (one image), then ``turns``; image paths by tag count."""
    messages = [{"role": "system", "content": "You are a robot."},
                _user('Task: "Find the Apple."\nAvailable_Actions: ...'), *turns]
    n = sum(m["content"].count("<image>") for m in messages)
    return {"messages": messages, "images": [f"img/{i}.png" for i in range(n)]}


def _echo(action: str) -> dict[str, str]:
    return _user(f'After executing your previous "{action}", you get this new image above.\nTo complete ...')


def _illegal() -> dict[str, str]:
    return {"role": "user", "content": INVALID_ACTION_PROMPT + "To complete your task, ..."}


def test_echo_and_matcher_rules(tmp_path: Path) -> None:
    recs = [
        # shelf24 without an echo: svll's parser cannot name it ("shelf24" vs "shelf" is 0.83 < 0.85);
        # the matcher drops the instance number and finds Shelf, which a later echo shows the room has.
        _transcript(_asst("", "navigate to shelf24"), _user("new frame"),
                    _asst("", "pickup Apple"), _echo("pickup Apple"),
                    _asst("", "navigate to Shelf"), _echo("navigate to Shelf"), _asst("", "end")),
        # The echo wins over the assistant's own, valid, object (the evaluator matched another one).
        _transcript(_asst("", "navigate to Desk"), _echo("navigate to CounterTop"), _asst("", "end")),
        # An unanswered last turn needs no valid action; an illegal-action answer's turn is not parsed.
        _transcript({"role": "assistant", "content": "no decision at all"}, _illegal(),
                    _asst("", "observe"), _echo("observe"), {"role": "assistant", "content": "I will fly."}),
    ]
    res = read_embodied_reasoner(_write(tmp_path, recs))
    assert [s.action for s in res.steps] == [
        "Navigate(Shelf)", "Pick(Apple)", "Navigate(Shelf)", "TaskCompleted()",
        "Navigate(CounterTop)", "TaskCompleted()",
        "Observe()",
    ]
    assert (res.n_matched_objects, res.n_echo_differs, res.n_unanswered) == (1, 1, 1)
    assert (res.n_failed_actions, res.n_illegal_actions) == (1, 1)


ECHO_BAD = {
    # An echo the evaluator could not have written (not an AI2-THOR type).
    "unknown_echoed_object": ((_asst("", "navigate to Moon"), _echo("navigate to Moon"), _asst("", "end")),
                              "messages[3].content", "unknown object 'Moon'"),
    # No verb and no echo: nothing says what ran.
    "no_verb_no_echo": ((_asst("", "turn left"), _user("new frame"), _asst("", "end")),
                        "messages[2].content", "bad action 'turn left'"),
    # No assistant turn at all: not an episode.
    "no_assistant_turn": ((), "messages", "no assistant turn"),
}


@pytest.mark.parametrize("name", sorted(ECHO_BAD))
def test_echo_errors_name_the_turn(tmp_path: Path, name: str) -> None:
    turns, field, reason = ECHO_BAD[name]
    path = _write(tmp_path, [_transcript(*turns)])
    with pytest.raises(DataError, match=reason) as ei:
        read_embodied_reasoner(path)
    assert (ei.value.record, ei.value.field) == (0, field)


def test_echo_is_the_step_whatever_the_model_wrote(tmp_path: Path) -> None:
    both_spans = ("<DecisionMaking>navigate to Fridge</DecisionMaking>, or should I "
                  "<decisionmaking>open Fridge</decisionmaking>?")
    recs = [
        # No svll verb (a direction Embodied-Reasoner does not have, paraphrases): the echo says what ran.
        _transcript(_asst("", "turn left"), _echo("move forward"),
                    _asst("", "look around the room"), _echo("observe"),
                    _asst("", "go over to the fridge"), _echo("navigate to Fridge"), _asst("", "end")),
        # The evaluator reads the first span (case-sensitive), svll the last: another verb in svll's reading.
        _transcript({"role": "assistant", "content": both_spans}, _echo("navigate to Fridge"), _asst("", "end")),
    ]
    res = read_embodied_reasoner(_write(tmp_path, recs))
    assert [s.action for s in res.steps] == [
        "MoveForward()", "Observe()", "Navigate(Fridge)", "TaskCompleted()", "Navigate(Fridge)", "TaskCompleted()"]
    assert res.steps[3].history == ["MoveForward()", "Observe()", "Navigate(Fridge)"]
    assert (res.n_echo_differs, res.n_matched_objects, res.n_empty_episodes) == (4, 0, 0)


def test_episode_with_no_executed_action_has_no_steps(tmp_path: Path) -> None:
    def said(text: str) -> dict[str, str]:
        return {"role": "assistant", "content": text}

    recs = [
        # Every action rejected with <|feedback|>; the fourth identical one ends the episode unanswered.
        _transcript(*[t for _ in range(3) for t in (_asst("", "pickup Mug"), _feedback("pickup Mug"))],
                    _asst("", "pickup Mug")),
        # Three outputs naming no action, each answered by the illegal-action prompt; the fourth unanswered.
        _transcript(said("hmm"), _illegal(), said("let me think"), _illegal(), said("I am lost"), _illegal(),
                    said("still lost")),
        # One turn, never answered.
        _transcript(_asst("", "navigate to Fridge")),
        _transcript(_asst("", "observe"), _echo("observe"), _asst("", "end")),
    ]
    recs[2]["step_meta"] = []
    path = _write(tmp_path, recs)
    res = read_embodied_reasoner(path)
    assert [(s.episode_id, s.action, s.step) for s in res.steps] == [("3", "Observe()", 0), ("3", "TaskCompleted()", 1)]
    assert (res.n_records, res.n_skipped, res.n_empty_episodes, res.errors) == (4, 0, 3, [])
    assert (res.n_failed_actions, res.n_illegal_actions, res.n_unanswered) == (6, 3, 3)
    report = validate_file(path)
    assert report.ok and (report.n_bad_records, report.n_steps, report.counts.n_empty_episodes) == (0, 2, 3)
    assert "; 2 steps; 6 failed actions (3 <|feedback|>, 3 illegal-action prompts), 3 episodes with no executed " \
        "action, 0 echoed" in report.summary()


def test_mixed_log_set_converts_to_the_steps_er_executed(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # mixed.json: a normal episode, two with no executed action and one whose actions the evaluator
    # corrected; the strict reader gives exactly the actions its trajectory executed (init aside), and
    # the final ``end`` the evaluator stops on.
    res = read_embodied_reasoner(MIXED)
    for episode in _transcript_script().mixed_episodes():
        executed = [parse_action(f"{t['action']} {t['object'] or ''}").text
                    for t in episode.trajectory if t["success"] == 1 and t["action"] != "init"]
        if episode.messages[-1]["content"].endswith("<DecisionMaking>end</DecisionMaking>"):
            executed.append("TaskCompleted()")
        assert [s.action for s in res.steps if s.episode_id == episode.rid] == executed, episode.rid
    assert [s.action for s in res.steps if s.episode_id == "mixed_matcher_corrected"] == [
        "MoveForward()", "Observe()", "Navigate(Sink)", "Navigate(Fridge)", "TaskCompleted()"]
    counts = ("6 failed actions (3 <|feedback|>, 3 illegal-action prompts), 2 episodes with no executed action, "
              "4 echoed actions differing from the assistant's text, 2 unanswered last turns, "
              "0 objects resolved by the matcher")
    out = tmp_path / "s.jsonl"
    assert cli_main(["data", "convert", "--format", "embodied-reasoner", str(MIXED), "--out", str(out)]) == 0
    assert f"{MIXED}: 4 records -> 11 steps in {out}; {counts}; 0 records skipped" in capsys.readouterr().out
    assert cli_main(["data", "validate", str(MIXED)]) == 0
    assert f"ok: {MIXED} (embodied-reasoner): 4 records, 0 bad; 13 images, 0 unreadable; 11 steps; {counts}" \
        in capsys.readouterr().out


# sha256 of what the shipped Embodied-Reasoner assets convert to (steps as JSON, image paths relative to
# tests/assets), taken before the reader learned empty episodes and echoes that win over any text
# (issue 32): data that converted then converts byte for byte the same.
PINNED_CONVERSION = "641951dd52bbbdb76ce0eaf680396363f2a12079b634be9493ccb9401130aa37"


def test_conversion_of_shipped_data_is_pinned() -> None:
    digest = hashlib.sha256()
    sizes = []
    for name, on_error in (("er_sample/train.json", "raise"), ("er_transcripts/transcripts.json", "skip"),
                           ("er_transcripts/result.json", "raise")):
        steps = read_embodied_reasoner(ASSETS / name, on_error=on_error).steps
        sizes.append(len(steps))
        for s in steps:
            d = s.to_dict()
            d["images"] = [str(Path(p).relative_to(ASSETS.resolve())) for p in d["images"]]
            digest.update((json.dumps(d, sort_keys=True) + "\n").encode())
    assert sizes == [232, 17, 3]
    assert digest.hexdigest() == PINNED_CONVERSION


def test_step_meta_skips_unanswered_turns(tmp_path: Path) -> None:
    rec = _transcript(_asst("", "observe"), _echo("observe"), _asst("", "navigate to Fridge"))
    rec["step_meta"] = [{"category": "search"}]
    res = read_embodied_reasoner(_write(tmp_path, [rec]))
    assert [(s.action, s.meta["category"]) for s in res.steps] == [("Observe()", "search")]


def test_result_json_reads_like_its_transcript(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # result.json holds record 1's messages and a trajectory instead of "images": init, error (the
    # illegal output), observe, navigate to Fridge, navigate to Egg (success 0), open Fridge, end. The
    # success-1 entries with frames (init, observe, navigate, open) give the 4 images, in that order.
    res = read_embodied_reasoner(ASSETS / "er_transcripts" / "result.json")
    twin = [s for s in read_embodied_reasoner(TRANSCRIPTS, on_error="skip").steps if s.episode_id == "pick_egg_from_fridge"]
    assert [(s.action, s.images, s.history) for s in res.steps] == [(s.action, s.images, s.history) for s in twin]
    assert {s.episode_id for s in res.steps} == {"7_single_pickup_from_closerep_FloorPlan1_0"}
    assert (res.n_records, res.n_failed_actions, res.n_illegal_actions, res.n_unanswered) == (1, 2, 1, 1)
    rc = cli_main(["data", "validate", str(ASSETS / "er_transcripts" / "result.json")])
    assert rc == 0 and "1 records, 0 bad; 4 images, 0 unreadable" in capsys.readouterr().out
    # A frame too few: the mismatch names the trajectory; a bad frame path names its entry.
    rec = json.loads((ASSETS / "er_transcripts" / "result.json").read_text())
    rec["trajectory"][2]["images"] = None
    path = tmp_path / "result.json"
    path.write_text(json.dumps(rec))
    with pytest.raises(DataError, match="image count mismatch") as ei:
        read_embodied_reasoner(path, check_images=False)
    assert (ei.value.record, ei.value.field) == (0, "messages[11].content")
    rec["trajectory"][2]["images"] = ["a.png", 3]
    path.write_text(json.dumps(rec))
    with pytest.raises(DataError, match="must be a string") as ei:
        read_embodied_reasoner(path, check_images=False)
    assert ei.value.field == "trajectory[2].images[1]"
    rec["trajectory"] = {"not": "a list"}
    path.write_text(json.dumps(rec))
    with pytest.raises(DataError, match="must be a list") as ei:
        read_embodied_reasoner(path)
    assert ei.value.field == "trajectory"


def test_result_json_legal_lists_are_room_objects(tmp_path: Path) -> None:
    # No echo for "navigate to the kitchen sink", which svll's parser cannot name ("kitchensink" vs
    # "sink": ratio 8/15 = 0.53 < 0.85). The matcher needs Sink, which only the trajectory's legal lists
    # name: words [kitchen, sink] vs [sink] overlap 1/2, and "kitchensink" holds "sink": 4/11 + 0.25 =
    # 0.61 >= 0.5.
    rec = {"messages": _transcript(_asst("", "navigate to the kitchen sink"), _user("new frame"), _asst("", "end"))["messages"],
           "trajectory": [{"success": 1, "images": "img/0.png", "legal_locations": ["Sink"]},
                          {"success": 1, "images": ["img/1.png"]}]}
    res = read_embodied_reasoner(_write(tmp_path, [rec]))
    assert [s.action for s in res.steps] == ["Navigate(Sink)", "TaskCompleted()"]
    assert res.n_matched_objects == 1
    del rec["trajectory"][0]["legal_locations"]
    with pytest.raises(DataError, match="room objects \\(none\\)"):
        read_embodied_reasoner(_write(tmp_path, [rec]))
