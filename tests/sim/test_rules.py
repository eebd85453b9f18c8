"""Every precondition rejects what it should, says why, and leaves the state exactly as it was."""

from __future__ import annotations

import pytest
from sim_helpers import make_kitchen

from svll.actions import Action
from svll.sim.rules import apply_action
from svll.sim.world import SimState


def _at(state: SimState, place: str | None, **changes: object) -> SimState:
    s = state.clone()
    s.place = place
    s.frame = "close" if place else "entrance"
    s.seen = frozenset(["Fridge", "CounterTop", "Microwave", "SinkBasin", "Drawer", "Cabinet", "Desk"])
    for k, v in changes.items():
        setattr(s, k, v)
    return s


CASES = [
    # (place, changes, action, words in the feedback)
    (None, {"seen": frozenset(["Fridge"])}, "Navigate(Desk)", "have not seen"),
    (None, {"seen": frozenset(["Fridge"])}, "Navigate(Toilet)", "have not seen"),
    ("Fridge", {}, "Navigate(Fridge)", "already at"),
    ("Fridge", {}, "Navigate(Apple)", "not a receptacle"),
    (None, {}, "Pick(Mug)", "entrance"),
    ("Fridge", {}, "Pick(Apple)", "closed"),
    ("CounterTop", {}, "Pick(Apple)", "no Apple"),
    ("CounterTop", {"held": "Pen", "location": {"Apple": "Fridge", "Mug": "CounterTop", "Pen": None}}, "Pick(Mug)", "hand is full"),
    ("SinkBasin", {}, "Pick(Faucet)", "cannot be picked up"),
    ("CounterTop", {}, "Pick(CounterTop)", "cannot be picked up"),
    ("Fridge", {}, "Place(Fridge)", "not holding"),
    ("Fridge", {"held": "Mug", "location": {"Apple": "Fridge", "Mug": None, "Pen": "Desk"}}, "Place(Fridge)", "closed"),
    ("CounterTop", {"held": "Mug", "location": {"Apple": "Fridge", "Mug": None, "Pen": "Desk"}}, "Place(Fridge)", "not at the Fridge"),
    ("Drawer", {"held": "Mug", "location": {"Apple": "Fridge", "Mug": None, "Pen": "Desk"}}, "Place(Drawer)", "cannot be put"),
    ("Microwave", {}, "Open(Microwave)", "already open"),
    ("Fridge", {}, "Close(Fridge)", "already closed"),
    ("CounterTop", {}, "Open(CounterTop)", "cannot be opened"),
    ("CounterTop", {}, "Open(Fridge)", "not at the Fridge"),
    ("CounterTop", {}, "Toggle(CounterTop)", "cannot be switched"),
    ("CounterTop", {}, "Toggle(Mug)", "cannot be switched"),
    ("CounterTop", {}, "Toggle(DeskLamp)", "no DeskLamp"),
    ("Microwave", {}, "Toggle(Microwave)", "Close the Microwave"),
    ("Microwave", {"is_open": {"Fridge": False, "Microwave": False, "Drawer": True, "Cabinet": False},
                   "is_on": {"Microwave": True, "DeskLamp": True, "Faucet": False}}, "Open(Microwave)", "running"),
    ("Fridge", {}, "MoveForward()", "MoveForward"),
]


@pytest.mark.parametrize(("place", "changes", "action", "words"), CASES, ids=[c[2] + "@" + str(c[0]) for c in CASES])
def test_precondition_rejects_and_changes_nothing(place, changes, action, words) -> None:
    scene, start = make_kitchen()
    state = _at(start, place, **changes)
    before = state.clone()
    out = apply_action(scene, state, Action.from_text(action))
    assert not out.executed
    assert words in out.feedback, out.feedback
    assert state == before  # every field, what the agent has seen included


def test_effects() -> None:
    scene, state = make_kitchen()
    assert state.seen == frozenset(["Fridge", "CounterTop", "Microwave", "SinkBasin"])  # the front sector
    steps = [
        ("Navigate(Fridge)", lambda s: s.place == "Fridge" and s.frame == "close"),
        ("Open(Fridge)", lambda s: s.is_open["Fridge"] and s.visible_at("Fridge") == ("Apple",)),
        ("Pick(Apple)", lambda s: s.held == "Apple" and s.location["Apple"] is None),
        ("Navigate(Microwave)", lambda s: s.place == "Microwave"),
        ("Place(Microwave)", lambda s: s.held is None and s.location["Apple"] == "Microwave"),
        ("Close(Microwave)", lambda s: not s.is_open["Microwave"] and s.visible_at("Microwave") == ()),
        ("Toggle(Microwave)", lambda s: s.is_on["Microwave"]),
        ("Observe()", lambda s: s.frame == "observe" and s.seen == frozenset(scene.receptacles)),
        ("Navigate(Desk)", lambda s: s.place == "Desk"),
        ("Toggle(DeskLamp)", lambda s: not s.is_on["DeskLamp"]),
        ("TaskCompleted()", lambda s: True),
    ]
    for text, check in steps:
        out = apply_action(scene, state, Action.from_text(text))
        assert out.executed, (text, out.feedback)
        assert check(state), text


def test_state_key_ignores_knowledge_but_equality_does_not() -> None:
    scene, state = make_kitchen()
    before = state.clone()
    apply_action(scene, state, Action("Observe"))
    assert state.key() == before.key()
    assert state != before
    clone = state.clone()
    clone.location["Mug"] = "Fridge"
    assert state.location["Mug"] == "CounterTop" and clone.key() != state.key()
