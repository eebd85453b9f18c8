"""Tests of svll.actions: canonical form, tolerant parsing, Embodied-Reasoner strings."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from svll.actions import (
    ACTION_VERBS_HELP,
    NO_ARG_VERBS,
    OBJECT_TYPES,
    VERBS,
    Action,
    from_embodied_reasoner,
    parse_action,
    parse_action_lenient,
    to_embodied_reasoner,
)
from svll.errors import ActionParseError, ActionTypeError

ARG_VERBS = [v for v in VERBS if v not in NO_ARG_VERBS]


def _actions() -> st.SearchStrategy[Action]:
    with_arg = st.builds(Action, st.sampled_from(ARG_VERBS), st.sampled_from(OBJECT_TYPES))
    without = st.builds(Action, st.sampled_from(sorted(NO_ARG_VERBS)))
    return st.one_of(with_arg, without)


def test_vocabulary() -> None:
    assert VERBS == (
        "Navigate", "Pick", "Place", "Open", "Close", "Toggle", "Observe", "MoveForward",
        "TaskCompleted",
    )
    assert list(OBJECT_TYPES) == sorted(OBJECT_TYPES)
    assert len(OBJECT_TYPES) == len(set(OBJECT_TYPES)) >= 120
    for t in ("CounterTop", "Fridge", "SinkBasin", "Apple", "KeyChain", "DeskLamp", "TVStand"):
        assert t in OBJECT_TYPES
    for v in VERBS:
        assert f"{v}(" in ACTION_VERBS_HELP


@pytest.mark.parametrize(
    ("action", "text", "er"),
    [
        (Action("Navigate", "CounterTop"), "Navigate(CounterTop)", "navigate to CounterTop"),
        (Action("Pick", "Apple"), "Pick(Apple)", "pickup Apple"),
        (Action("Place", "Fridge"), "Place(Fridge)", "put in Fridge"),
        (Action("Open", "Drawer"), "Open(Drawer)", "open Drawer"),
        (Action("Close", "Cabinet"), "Close(Cabinet)", "close Cabinet"),
        (Action("Toggle", "DeskLamp"), "Toggle(DeskLamp)", "toggle DeskLamp"),
        (Action("Observe"), "Observe()", "observe"),
        (Action("MoveForward"), "MoveForward()", "move forward"),
        (Action("TaskCompleted"), "TaskCompleted()", "end"),
    ],
)
def test_every_verb_round_trips(action: Action, text: str, er: str) -> None:
    assert action.text == text == str(action)
    assert parse_action(text) == action
    assert Action.from_text(text) == action
    assert to_embodied_reasoner(action) == er
    assert from_embodied_reasoner(er) == action
    assert parse_action(er) == action


@pytest.mark.parametrize(
    ("verb", "arg"),
    [("Fly", "Apple"), ("Navigate", None), ("Observe", "Apple"), ("Pick", ""), ("Pick", "Apple|1"),
     ("Pick", "two words"), ("navigate", "Apple")],
)
def test_action_validation(verb: str, arg: str | None) -> None:
    with pytest.raises(ActionParseError):
        Action(verb, arg)


@given(_actions())
def test_canonical_round_trip(action: Action) -> None:
    assert parse_action(action.text) == action
    assert parse_action(f"I think the best move is {action.text} now.") == action
    assert parse_action(action.text.lower()) == action


@given(_actions())
def test_er_round_trip(action: Action) -> None:
    er = to_embodied_reasoner(action)
    assert from_embodied_reasoner(er) == action
    assert from_embodied_reasoner(er.upper()) == action
    assert parse_action(f"<DecisionMaking>{er}</DecisionMaking>") == action


@given(st.text())
def test_lenient_never_raises_on_text(s: str) -> None:
    out = parse_action_lenient(s)
    assert out is None or isinstance(out, Action)


@given(st.one_of(st.none(), st.integers(), st.floats(), st.binary(), st.lists(st.text()),
                 st.dictionaries(st.text(), st.integers())))
def test_lenient_refuses_what_is_not_text(x: object) -> None:
    # a non-string (e.g. a policy's output) is an error naming the type, never an invalid action
    with pytest.raises(ActionTypeError, match=f"must be a string, got {type(x).__name__}"):
        parse_action_lenient(x)  # type: ignore[arg-type]


def test_lenient_turns_only_parse_errors_into_none(monkeypatch: pytest.MonkeyPatch) -> None:
    import svll.actions

    assert parse_action_lenient("fly to the moon") is None  # the parser's own error: no action

    def broken(*args: object) -> None:
        raise RuntimeError("a bug in the parser")

    monkeypatch.setattr(svll.actions, "_parse_canonical", broken)
    with pytest.raises(RuntimeError, match="a bug in the parser"):  # any other exception propagates
        parse_action_lenient("Navigate(CounterTop)")


@given(st.text(alphabet="<>/()DecisionMakingnavigatetoputinend |feedback", max_size=60))
def test_lenient_never_raises_on_tag_soup(s: str) -> None:
    parse_action_lenient(s)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("navigate to countertop", "Navigate(CounterTop)"),
        ("NAVIGATE   TO    CounterTop", "Navigate(CounterTop)"),
        ("pickup  Apple", "Pick(Apple)"),
        ("pick up the apple", "Pick(Apple)"),
        ("put Fridge", "Place(Fridge)"),
        ("put in fridge", "Place(Fridge)"),
        ("  Move Forward  ", "MoveForward()"),
        ("END", "TaskCompleted()"),
        ("navigate ( countertop )", "Navigate(CounterTop)"),
        ("task completed()", "TaskCompleted()"),
        ("Navigate(counter top)", "Navigate(CounterTop)"),
        ("Navigate(Countertop)", "Navigate(CounterTop)"),
        ("navigate to counter top", "Navigate(CounterTop)"),
        ("navigate to CounterTops", "Navigate(CounterTop)"),
        ("navigate to CounterTop|-00.08|+01.15|00.00", "Navigate(CounterTop)"),
        ("Action: Open(Fridge).", "Open(Fridge)"),
        ("The Fridge is closed, so I will open the Fridge.", "Open(Fridge)"),
        ("Everything is done. end", "TaskCompleted()"),
    ],
)
def test_odd_case_spacing_and_surrounding_text(text: str, expected: str) -> None:
    assert parse_action(text).text == expected
    assert parse_action_lenient(text).text == expected  # type: ignore[union-attr]


def test_decision_making_span_wins() -> None:
    text = (
        "Earlier I considered Pick(Apple) and navigate to Sofa. "
        "<DecisionMaking>navigate to DiningTable</DecisionMaking> then Open(Fridge)"
    )
    assert parse_action(text) == Action("Navigate", "DiningTable")
    assert parse_action("<decisionmaking> OBSERVE </decisionmaking>") == Action("Observe")
    # The last span is the decision.
    two = "<DecisionMaking>observe</DecisionMaking> hmm <DecisionMaking>end</DecisionMaking>"
    assert parse_action(two) == Action("TaskCompleted")
    # A bad span is not rescued by text outside it.
    assert parse_action_lenient("Pick(Apple) <DecisionMaking>fly away</DecisionMaking>") is None


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("navigate to Spaceship", "unknown object"),
        ("Pick(Unicorn)", "unknown object"),
        ("Observe(Apple)", "takes no argument"),
        ("Navigate()", "needs an object"),
        ("<DecisionMaking>dance</DecisionMaking>", "unknown action"),
        ("<DecisionMaking> </DecisionMaking>", "empty"),
        ("I am not sure what to do.", "no action found"),
        ("", "no action found"),
    ],
)
def test_strict_errors_are_clear(text: str, message: str) -> None:
    with pytest.raises(ActionParseError, match=message):
        parse_action(text)
    assert parse_action_lenient(text) is None


def test_strict_rejects_non_string() -> None:
    with pytest.raises(ActionParseError, match="string"):
        parse_action(42)  # type: ignore[arg-type]
    with pytest.raises(ActionParseError):
        from_embodied_reasoner("Navigate to")
    with pytest.raises(ActionParseError):
        from_embodied_reasoner("I will navigate to CounterTop")


def test_close_match_is_conservative() -> None:
    for name, known in (("Countertop", "CounterTop"), ("counter top", "CounterTop"), ("sink basin", "SinkBasin"),
                        ("Fridgee", "Fridge")):
        assert parse_action(f"Navigate({name})") == Action("Navigate", known)
    # Short or distant names are not guessed.
    for name in ("Pat", "Table", "Spaceship"):
        with pytest.raises(ActionParseError, match="unknown object"):
            parse_action(f"Navigate({name})")


def test_known_objects_override() -> None:
    known = ["Widget", "RedBox"]
    assert parse_action("pickup widget", known) == Action("Pick", "Widget")
    assert parse_action("Navigate(red box)", known) == Action("Navigate", "RedBox")
    assert parse_action_lenient("pickup Apple", known) is None
    assert parse_action("observe", known) == Action("Observe")


# --- Embodied-Reasoner's object matcher --------------------------------------------------------------

ROOM = ["CounterTop", "Shelf", "Fridge", "Mug", "Cabinet", "DiningTable", "SinkBasin", "Sink", "Pan", "Pen",
        "GarbageCan", "CoffeeMachine", "SideTable"]


@pytest.mark.parametrize(
    ("description", "expected"),
    [
        ("navigate to CounterTop", "CounterTop"),  # the last word, exactly (ER's first rule)
        ("put in Fridge", "Fridge"),
        ("navigate to the kitchen counter", "CounterTop"),  # free text: word overlap
        ("pickup shelf24", "Shelf"),  # an instance number
        ("navigate to Mug|+01.00|+00.90|-01.20", "Mug"),  # an objectId
        ("open cabinets", "Cabinet"),  # plural, lower case
        ("toggle coffee maker", "CoffeeMachine"),
        ("navigate to garbage bin", "GarbageCan"),
        ("pickup pan", "Pan"),  # short types match exactly, not Pen
        ("navigate to the window", None),  # nothing close: ER's "No Suitable Object"
        ("navigate to", None),
    ],
)
def test_match_er_object(description: str, expected: str | None) -> None:
    from svll.actions import match_er_object

    assert match_er_object(description, ROOM) == expected


def test_match_er_object_last_word_is_case_sensitive_then_falls_back() -> None:
    from svll.actions import match_er_object

    # "mug" is not a room object as written, so the last-word rule does not apply; the matcher does.
    assert match_er_object("pickup mug", ["Mug", "Mirror"]) == "Mug"
    # ties go to the object listed first
    assert match_er_object("navigate to x", ["Ab", "Cd"]) is None
    assert match_er_object("pickup Apple", []) is None
    assert match_er_object(None, ROOM) is None  # type: ignore[arg-type]
