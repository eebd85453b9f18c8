"""The loop detector: some window of K+1 consecutive world states holds at most two distinct states."""

from __future__ import annotations

import pytest
from eval_fakes import FakeEnv, ScriptedPolicy, make_task

from svll.eval.metrics import detect_loop, loop_rate
from svll.eval.runner import run_episodes


@pytest.mark.parametrize("k", [2, 3, 4, 6])
def test_oscillation_trips_at_k_and_not_before(k):
    # Start state "s", then a distinct state "t", then an A/B oscillation beginning at index 2.
    states = ["s", "t"] + ["A", "B"] * 10
    assert detect_loop(states[: 2 + k], k) is None  # k states of the oscillation: one short
    assert detect_loop(states[: 2 + k + 1], k) == 2 + k
    assert detect_loop(states, k) == 2 + k


@pytest.mark.parametrize("k", [2, 4, 5])
def test_stalling_trips_at_k_and_not_before(k):
    states = ["s", "t", "u"] + ["A"] * 12
    assert detect_loop(states[: 3 + k - 1], k) is None
    assert detect_loop(states, k) == 2 + k  # "u" then k "A"s: two distinct states in k+1
    assert detect_loop(["A"] * (k + 1), k) == k
    assert detect_loop(["A"] * k, k) is None


def test_three_states_in_every_window_is_no_loop():
    assert detect_loop(["A", "B", "C"] * 10, 4) is None
    assert detect_loop([f"s{i}" for i in range(40)], 4) is None
    with pytest.raises(ValueError):
        detect_loop(["A"], 0)


def _run(script, *, stop_on_loop=False, k=4):
    task = make_task("pick", "Apple", task_id="loop")
    policy = ScriptedPolicy({"loop": script})
    ep = run_episodes(policy, FakeEnv, [task], progress=False, loop_k=k, stop_on_loop=stop_on_loop)[0]
    assert ep.loop_step == detect_loop(ep.state_keys, k) and ep.loop == (ep.loop_step is not None)  # one detector
    return ep


def test_open_close_oscillation_in_an_episode():
    # Navigate(Fridge) reaches state F0; Open/Close then alternate F1/F0.
    osc = ["Navigate(Fridge)"] + ["Open(Fridge)", "Close(Fridge)"] * 5
    ep = _run(osc[: 1 + 3] + ["Navigate(CounterTop)", "Navigate(DiningTable)"])  # 3 oscillating actions: no loop
    assert not ep.loop and ep.loop_step is None
    ep = _run(osc)
    assert ep.loop and ep.loop_step == 1 + 4  # the K-th oscillating action completes the window
    assert ep.end_reason == "task_completed" and ep.steps == len(osc) + 1


def test_stalling_on_unparseable_output_in_an_episode():
    ep = _run(["gibberish"] * 2 + ["Navigate(Fridge)", "Navigate(CounterTop)", "Navigate(Fridge)"])
    assert not ep.loop  # S S S F C: three states in the only full window
    ep = _run(["gibberish"] * 10)
    assert ep.loop and ep.loop_step == 4  # the start state and K unchanged ones
    ep = _run(["gibberish"] * 3 + ["Navigate(Fridge)", "Navigate(CounterTop)"], stop_on_loop=True)
    assert ep.loop_step == 4 and ep.steps == 4  # not stopped after 3 (not before K), stopped at K


def test_stop_on_loop_ends_the_episode_there():
    ep = _run(["Navigate(Fridge)"] + ["Open(Fridge)", "Close(Fridge)"] * 10, stop_on_loop=True)
    assert ep.end_reason == "loop" and ep.steps == 5 and ep.loop_step == 5
    assert not ep.success
    assert loop_rate([ep]).value == 1.0
