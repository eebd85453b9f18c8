"""Write tests/assets/er_transcripts/: hand-made Embodied-Reasoner evaluator transcripts.

``transcripts.json`` is a JSON list of ``{"id", "messages", "images"}`` records shaped exactly as
Embodied-Reasoner's evaluator (``evaluate/evaluate.py``, ``get_trajectory``) builds ``messages`` and
``images``, with the user turns written from its templates (``evaluate/prompt.py``):

- the first user turn: one ``<image>`` and ``TASK_PREFIX_PUT`` (its default LOCAL mode);
- after an executed action: one ``<image>`` (``observe`` too: the evaluator sends one stitched
  frame) and ``USER_IMAGE_PREFIX`` echoing the executed ``"<action> <object>"``, or
  ``USER_IMAGE_PREFIX_MOVE_FORWARD`` after ``move forward``;
- after an action it could not execute: no image, a ``<|feedback|>`` text and
  ``USER_IMAGE_PREFIX_ERROR``;
- after an output naming no action: no image, ``INVALID_ACTION_PROMPT`` + ``USER_IMAGE_PREFIX_ERROR``;
- the last assistant turn is never answered.

The five records (what svll must read from them is worked out in tests/data/test_embodied_reasoner.py):

0. the model writes ``navigate to the kitchen counter`` and ``navigate to shelf24``; the evaluator
   executed, and echoes, ``navigate to CounterTop`` and ``navigate to Shelf``; a ``pickup Apple`` it
   could not execute gets a ``<|feedback|>`` turn; ``move forward``; ends with ``end``.
1. an output with no ``<DecisionMaking>`` gets the illegal-action prompt; a ``navigate to the egg``
   the evaluator matched to Egg (not navigable) gets a ``<|feedback|>`` turn; the episode hits its
   limit after ``pickup Egg``, never answered.
2. a user turn without the echo (``USER_IMAGE_PREFIX_ERROR`` after the image, as a hand conversion
   may write it) follows ``pickup the red apple``: the matcher must resolve it (Apple, which the
   record's feedback text names).
3. the same without an echo for ``navigate to the spaceship``: nothing in the room matches.
4. a clean episode: ``observe``, ``navigate to Drawer``, ``open Drawer``, ``end``.

``mixed.json`` is a log set as a run of the evaluator over a weak model leaves it, in the same shape:

0. a normal episode: ``navigate to CounterTop``, ``pickup Apple``, ``navigate to Fridge``, ``open
   Fridge``, ``put Fridge``, ``end``.
1. an episode with no executed action: three outputs naming no action, each answered by the
   illegal-action prompt; the evaluator stops after three model calls in a row since it last ran an
   action (``MAX_MODEL_INFER_COUNT``), so the fourth output is never answered.
2. an episode with no executed action: ``pickup Mug`` three times, each answered by ``<|feedback|>``;
   the fourth identical output ends the episode unanswered (the same action a fourth time in a row).
3. matcher-corrected actions: the evaluator reads the first ``<DecisionMaking>`` span (case-sensitive),
   svll the last (any case): a turn whose first span is ``move forward`` and whose last is ``turn left``
   (no svll verb) is echoed ``move forward``; ``observe`` then ``look around the room`` is echoed
   ``observe``; ``navigate to Sink`` then ``toggle Faucet`` (another verb) is echoed ``navigate to
   Sink``; ``navigate to the white box`` (the matcher picked the Fridge) is echoed ``navigate to
   Fridge``; then ``end``.

``result.json`` is record 1 as the evaluator's ``test`` saves it: ``messages`` and the ``trajectory``
(one entry per executed, failed or illegal action, then ``end``), no ``images`` list.

Frames are 8x8 single-colour PNGs, one per executed turn. Deterministic.

Run: python scripts/make_er_transcripts.py
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from PIL import Image

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "tests" / "assets" / "er_transcripts"

# The evaluator's prompt texts (evaluate/prompt.py), verbatim.
EMBODIED_SYSTEM_PROMPT = (
    "You are a robot in given room. You need to complete the tasks according to human instructions. We provide "
    "an Available_Actions set and the corresponding explanations for each action. Each step, you should select "
    "one action from Available_Actions."
)
TASK_PREFIX_PUT = """This is an image from your frontal perspective. Please select an action from the Available_Actions and fill in the arguments.
Task: "{task_name}"
Available_Actions: {{
"navigate to <object>": Move to the object.
"pickup <object>": Pick up the object.
"put <object>": Put the item in your hand into or on the object.
"toggle <object>": Switch the object on or off.
"open <object>": Open the object (container), and you will see inside the object.
"close <object>": Close the object.
"observe": You can obtain image of your directly rear, left, and right perspectives.
"move forward": Move forward to see more clearly.
"end": If you think you have completed the task, please output "end".}}
Before making each decision, you can think, plan, and even reflect step by step, and then output your final action.
Your final action must strictly follow format: <DecisionMaking>Your Action</DecisionMaking>, for example, <DecisionMaking>observe</DecisionMaking>."""  # noqa: E501
USER_IMAGE_PREFIX = """After executing your previous "{action}", you get this new image above.
To complete your task, you can think step by step at first and then output your new action from the Available_Actions.
Your action must strictly follow format: <DecisionMaking>Your Action</DecisionMaking>, for example, <DecisionMaking>observe</DecisionMaking>."""  # noqa: E501
USER_IMAGE_PREFIX_ERROR = """To complete your task, you can think step by step at first and then output your new action from the Available_Actions.
Your action must strictly follow format: <DecisionMaking>Your Action</DecisionMaking>, for example, <DecisionMaking>observe</DecisionMaking>."""  # noqa: E501
USER_IMAGE_PREFIX_MOVE_FORWARD = """After executing your previous "{action}", you get this new image above.
You can use "navigate to <object>" to reach nearby, larger objects for closer inspection.
To complete your task, you can think step by step at first and then output your new action from the Available_Actions.
Your action must strictly follow format: <DecisionMaking>Your Action</DecisionMaking>, for example, <DecisionMaking>observe</DecisionMaking>."""  # noqa: E501
INVALID_ACTION_PROMPT = """Action is illegal. Please select an action from the Available_Actions."""


def feedback_navigate(action: str, item: str, raw_action: str) -> str:
    """The evaluator's text for a navigation to a matched object that is not navigable."""
    return (
        f'<|feedback|>Action: "{action}" is illegal, "{item}" is the most relevant item in this room and '
        f'"{raw_action}". Object: "{item}" is not currently navigable, you can try "navigate to <object>" to '
        "reach nearby, larger objects for closer observation.\n"
    )


def feedback_interact(action: str, item: str, raw_action: str) -> str:
    """The evaluator's text for an interaction with an object that is not available."""
    return (
        f"<|feedback|>Action: {raw_action} is illegal, Object: {item} is currently unavailable for interaction. "
        f"Possible situations include: {item} does not exist in your current view; you are too far away from "
        f"{item}; the {item} cannot perform operation {action}.\nYou can try \"move forward\" to approach the "
        'target object or "navigate to <object>" to reach nearby, larger objects for closer inspection.'
    )


_ACTION_NAMES = ("navigate to", "pickup", "put", "toggle", "open", "close", "observe", "move forward", "end")


def _split(executed: str) -> tuple[str, str | None]:
    """``"navigate to CounterTop"`` -> ``("navigate to", "CounterTop")``: the evaluator's action and item."""
    name = next(n for n in _ACTION_NAMES if executed.startswith(n))
    return name, executed[len(name):].strip() or None


class Episode:
    """Builds one record turn by turn, as the evaluator's loop appends them (and its trajectory)."""

    def __init__(self, rid: str, task: str, room: tuple[str, ...] = ()) -> None:
        self.rid = rid
        self.task = task
        self.room = list(room)  # the trajectory's legal_locations / legal_objects
        self.messages: list[dict[str, str]] = [{"role": "system", "content": EMBODIED_SYSTEM_PROMPT}]
        self.images: list[str] = []
        self.trajectory: list[dict[str, Any]] = []
        self._response = ""
        self._step("init", None, 1, self._user_image(TASK_PREFIX_PUT.format(task_name=task)))

    def _user_image(self, text: str) -> str:
        path = f"images/{self.rid}_{len(self.images)}.png"
        self.images.append(path)
        self.messages.append({"role": "user", "content": "<image>" + text})
        return path

    def _step(self, action: str, item: str | None, success: int, images: Any, error: str = "") -> None:
        self.trajectory.append({
            "response": self._response, "action": action, "object": item, "legal_locations": self.room,
            "legal_objects": self.room, "success": success, "errorInfo": error, "images": images,
        })

    def model(self, thought: str, action: str | None) -> Episode:
        """An assistant turn; ``action=None``: an output without a <DecisionMaking> span."""
        return self.said(thought if action is None else f"{thought} <DecisionMaking>{action}</DecisionMaking>")

    def said(self, text: str) -> Episode:
        """An assistant turn whose whole output is ``text``."""
        self.messages.append({"role": "assistant", "content": text})
        self._response = text
        return self

    def executed(self, echoed: str) -> Episode:
        """The answer to an executed action: one frame and the echo of what was executed."""
        template = USER_IMAGE_PREFIX_MOVE_FORWARD if echoed == "move forward" else USER_IMAGE_PREFIX
        self._step(*_split(echoed), 1, self._user_image(template.format(action=echoed)))
        return self

    def executed_without_echo(self) -> Episode:
        """An executed action answered by a frame but no echo (a hand conversion's wording)."""
        self._user_image(USER_IMAGE_PREFIX_ERROR)
        return self

    def failed(self, feedback: str, action: str, item: str) -> Episode:
        """The answer to an action the evaluator could not execute."""
        self.messages.append({"role": "user", "content": feedback + USER_IMAGE_PREFIX_ERROR})
        self._step(action, item, 0, None, feedback)
        return self

    def illegal(self) -> Episode:
        """The answer to an output that names no action."""
        self.messages.append({"role": "user", "content": INVALID_ACTION_PROMPT + USER_IMAGE_PREFIX_ERROR})
        self._step("error", None, 0, [], INVALID_ACTION_PROMPT)
        return self

    def record(self) -> dict[str, Any]:
        return {"id": self.rid, "messages": self.messages, "images": self.images}

    def result_json(self, identity: int, scene: str, tasktype: str, key_actions: list[str]) -> dict[str, Any]:
        """The evaluator's result.json for the episode (without its metrics and time, which svll does
        not read): its loop always closes the trajectory with an ``end`` entry."""
        self._step("end", None, 1, [])
        return {
            "identity": identity, "scene": scene, "tasktype": tasktype, "instruction_idx": 0,
            "model": "Qwen2.5-VL-3B-Instruct", "taskname": self.task, "trajectory": self.trajectory,
            "messages": self.messages, "key_actions": key_actions, "maxstep": 24,
        }


def episodes() -> list[Episode]:
    e0 = (
        Episode("put_apple_on_shelf", "Please put the Apple on the Shelf.")
        .model("The Apple is probably on the counter.", "navigate to the kitchen counter")
        .executed("navigate to CounterTop")
        .model("I see an Apple at the back of the counter.", "pickup Apple")
        .failed(feedback_interact("pickup", "Apple", "pickup Apple"), "pickup", "Apple")
        .model("It is too far away; I will step closer.", "move forward")
        .executed("move forward")
        .model("Now it is within reach.", "pickup Apple")
        .executed("pickup Apple")
        .model("I hold the Apple. The shelf is on the left.", "navigate to shelf24")
        .executed("navigate to Shelf")
        .model("I am at the Shelf.", "put Shelf")
        .executed("put Shelf")
        .model("The Apple is on the Shelf.", "end")
    )
    e1 = (
        Episode("pick_egg_from_fridge", "Take the Egg out of the Fridge.", ("CounterTop", "Fridge", "Sink"))
        .model("Let me look around first, then decide. I will observe.", None)
        .illegal()
        .model("I will look around.", "observe")
        .executed("observe")
        .model("The Fridge is behind me.", "navigate to Fridge")
        .executed("navigate to Fridge")
        .model("The egg must be close.", "navigate to the egg")
        .failed(feedback_navigate("navigate to", "Egg", "navigate to the egg"), "navigate to", "Egg")
        .model("I should open the Fridge.", "open Fridge")
        .executed("open Fridge")
        .model("The Egg is inside.", "pickup Egg")
    )
    e2 = (
        Episode("find_apple_on_table", "Could you pick up the Apple for me?")
        .model("I will start at the counter.", "navigate to CounterTop")
        .executed("navigate to CounterTop")
        .model("Is that an Apple?", "pickup Apple")
        .failed(feedback_interact("pickup", "Apple", "pickup Apple"), "pickup", "Apple")
        .model("No Apple here; the table next.", "navigate to the dining table")
        .executed("navigate to DiningTable")
        .model("A red apple lies on the table.", "pickup the red apple")
        .executed_without_echo()
        .model("I am holding the Apple.", "end")
    )
    e3 = (
        Episode("find_the_mug", "Where is the Mug?")
        .model("The counter first.", "navigate to CounterTop")
        .executed("navigate to CounterTop")
        .model("Something shiny over there.", "navigate to the spaceship")
        .executed_without_echo()
        .model("Done.", "end")
    )
    e4 = (
        Episode("open_the_drawer", "Please open the Drawer.")
        .model("I will look around.", "observe")
        .executed("observe")
        .model("The Drawer is to my right.", "navigate to Drawer")
        .executed("navigate to Drawer")
        .model("I will open it.", "open Drawer")
        .executed("open Drawer")
        .model("The Drawer is open.", "end")
    )
    return [e0, e1, e2, e3, e4]


def mixed_episodes() -> list[Episode]:
    """The records of ``mixed.json`` (see the module's docstring)."""
    normal = (
        Episode("mixed_normal", "Put the Apple in the Fridge.")
        .model("The Apple should be on the counter.", "navigate to CounterTop")
        .executed("navigate to CounterTop")
        .model("There it is.", "pickup Apple")
        .executed("pickup Apple")
        .model("Now the Fridge.", "navigate to Fridge")
        .executed("navigate to Fridge")
        .model("It is closed.", "open Fridge")
        .executed("open Fridge")
        .model("In it goes.", "put Fridge")
        .executed("put Fridge")
        .model("The Apple is in the Fridge.", "end")
    )
    illegal = Episode("mixed_all_illegal", "Find the Mug.")
    for thought in ("I am not sure what to do.", "Maybe I should turn around.", "Let me think again."):
        illegal.model(thought, None).illegal()
    illegal.model("I will look around.", "observe")
    feedback = Episode("mixed_all_feedback", "Pick up the Mug.")
    for _ in range(3):
        feedback.model("The Mug is right there.", "pickup Mug").failed(
            feedback_interact("pickup", "Mug", "pickup Mug"), "pickup", "Mug")
    feedback.model("The Mug is right there.", "pickup Mug")
    corrected = (
        Episode("mixed_matcher_corrected", "Wash the Apple in the Sink.", ("CounterTop", "Fridge", "Sink"))
        .said("The Sink is far. <DecisionMaking>move forward</DecisionMaking> and then "
              "<decisionmaking>turn left</decisionmaking>.")
        .executed("move forward")
        .said("The format is <DecisionMaking>observe</DecisionMaking>, so: "
              "<DecisionMaking>look around the room</DecisionMaking>")
        .executed("observe")
        .said("First <DecisionMaking>navigate to Sink</DecisionMaking>, then "
              "<DecisionMaking>toggle Faucet</DecisionMaking>")
        .executed("navigate to Sink")
        .model("The Apple may be in the white box.", "navigate to the white box")
        .executed("navigate to Fridge")
        .model("I give up.", "end")
    )
    return [normal, illegal, feedback, corrected]


def main() -> None:
    if OUT.exists():
        shutil.rmtree(OUT)
    (OUT / "images").mkdir(parents=True)
    records = [e.record() for e in episodes()]
    mixed = [e.record() for e in mixed_episodes()]
    n = 0
    for rec in records + mixed:
        for path in rec["images"]:
            Image.new("RGB", (8, 8), (37 * n % 256, 91 * n % 256, 173 * n % 256)).save(OUT / path)
            n += 1
    (OUT / "transcripts.json").write_text(json.dumps(records, indent=1) + "\n")
    (OUT / "mixed.json").write_text(json.dumps(mixed, indent=1) + "\n")
    (OUT / "result.json").write_text(json.dumps(result_json(), indent=4) + "\n")
    print(f"wrote {len(records)} + {len(mixed)} records, a result.json and {n} images to {OUT}")


def result_json() -> dict[str, Any]:
    """Record 1 as the evaluator saves it (the same messages and frames)."""
    keys = ["navigate to Fridge", "open Fridge", "pickup Egg", "close Fridge", "end"]
    return episodes()[1].result_json(7, "FloorPlan1", "single_pickup_from_closerep", keys)


if __name__ == "__main__":
    main()
