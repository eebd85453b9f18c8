from svll.data.prompts import HISTORY_PREFIX, build_messages, target_text, user_text
from svll.data.records import Step


def _step(history, images=1, thought=None):
    return Step("e0", len(history), "Put the Apple in the Fridge.", [f"/x/{i}.png" for i in range(images)],
                history, "Open(Fridge)", thought)


def _all_text(messages):
    return "\n".join(c["text"] for m in messages for c in m["content"] if c["type"] == "text")


def test_blocked_history_leaves_no_history_text():
    step = _step(["Navigate(CounterTop)", "Pick(Apple)", "Navigate(Fridge)"])
    text = _all_text(build_messages(step, history="blocked", include_target=False))
    assert HISTORY_PREFIX.strip() not in text
    for action in step.history:
        assert action not in text
    assert "none" not in text.lower().split("task:")[1], "blocked means absent, not a placeholder"


def test_full_history_lists_every_action_in_order():
    step = _step(["Navigate(CounterTop)", "Pick(Apple)", "Navigate(Fridge)"])
    text = user_text(step, history="full")
    assert "Previous actions: Navigate(CounterTop); Pick(Apple); Navigate(Fridge)." in text


def test_max_history_drops_the_oldest():
    step = _step(["Navigate(CounterTop)", "Pick(Apple)", "Navigate(Fridge)"])
    text = user_text(step, history="full", max_history=2)
    assert "Navigate(CounterTop)" not in text
    assert "Pick(Apple); Navigate(Fridge)" in text
    assert "Previous actions: none." in user_text(step, history="full", max_history=0)


def test_image_slots_follow_the_step_and_target_is_the_action():
    msgs = build_messages(_step([], images=3), history="full")
    assert [c["type"] for c in msgs[1]["content"]] == ["image", "image", "image", "text"]
    assert msgs[-1]["role"] == "assistant"
    assert msgs[-1]["content"][0]["text"] == "Open(Fridge)"


def test_thoughts_wrap_the_action_in_decision_making():
    step = _step([], thought="The fridge is closed.")
    assert target_text(step) == "Open(Fridge)"
    assert target_text(step, use_thoughts=True) == "The fridge is closed.\n<DecisionMaking>Open(Fridge)</DecisionMaking>"


def test_system_text_defaults_to_the_built_in_and_can_be_replaced():
    from svll.data.prompts import SYSTEM_PROMPT

    step = _step([])
    assert build_messages(step, history="full")[0]["content"][0]["text"] == SYSTEM_PROMPT
    custom = build_messages(step, history="full", system="Next action.")
    assert custom[0] == {"role": "system", "content": [{"type": "text", "text": "Next action."}]}
    assert custom[1:] == build_messages(step, history="full")[1:]


def test_mark_failed_marks_the_rejected_history_actions_only_when_asked():
    step = _step(["Navigate(Fridge)", "Pick(Apple)", "Navigate(CounterTop)"])
    step.meta["history_failed"] = [1]
    assert "Previous actions: Navigate(Fridge); Pick(Apple); Navigate(CounterTop)." in user_text(step, history="full")
    marked = user_text(step, history="full", mark_failed=True)
    assert "Previous actions: Navigate(Fridge); Pick(Apple) (failed); Navigate(CounterTop)." in marked
    # the indices are into the whole history: truncation keeps each mark on its action
    assert "Pick(Apple) (failed); Navigate(CounterTop)." in user_text(step, history="full", max_history=2,
                                                                      mark_failed=True)
    assert "Previous actions: Navigate(CounterTop)." in user_text(step, history="full", max_history=1, mark_failed=True)
    assert "(failed)" not in _all_text(build_messages(step, history="blocked", mark_failed=True))
    assert "(failed)" in _all_text(build_messages(step, history="full", mark_failed=True))
    # a step without the key has nothing to mark
    assert "(failed)" not in user_text(_step(["Pick(Apple)"]), history="full", mark_failed=True)
