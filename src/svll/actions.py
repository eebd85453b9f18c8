"""The action vocabulary of the planner and its text forms.

An :class:`Action` is a verb and at most one argument, an AI2-THOR object type in CamelCase (no
instance ids). Its canonical text is ``Navigate(CounterTop)``, ``Observe()``,
``TaskCompleted()``. Embodied-Reasoner writes the same actions as lower-case phrases
(``navigate to CounterTop``, ``pickup Apple``, ``put in Fridge``, ``observe``, ``end``); both
forms map onto each other.

Two parsers read model output or data:

- :func:`parse_action` is strict: it raises :class:`~svll.errors.ActionParseError` naming what
  is wrong (no action found, unknown verb, wrong number of arguments, unknown object).
- :func:`parse_action_lenient` returns ``None`` where the text holds no valid action (the strict
  parser's error); inside an episode that is an invalid action. A value that is not a string is
  an :class:`~svll.errors.ActionTypeError`, and any other exception propagates.

Both accept the canonical form and Embodied-Reasoner phrases in any case and spacing, with text
around the action; when a ``<DecisionMaking>...</DecisionMaking>`` span is present, its content
(the last such span) is the action. An argument is mapped onto a known object type exactly, then
case- and space-insensitively (``counter top`` -> ``CounterTop``), then by a conservative close
match (``Countertops`` -> ``CounterTop``).
"""

from __future__ import annotations

import difflib
import functools
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Literal, get_args

from svll.errors import ActionParseError, ActionTypeError, DataError

__all__ = [
    "ACTION_VERBS_HELP",
    "FEEDBACK_TAG",
    "HISTORY_ACTIONS",
    "IMAGE_TAG",
    "NO_ARG_VERBS",
    "OBJECT_TYPES",
    "VERBS",
    "Action",
    "HistoryActions",
    "er_key_actions",
    "from_embodied_reasoner",
    "match_er_object",
    "parse_action",
    "parse_action_lenient",
    "to_embodied_reasoner",
]

VERBS: tuple[str, ...] = (
    "Navigate",
    "Pick",
    "Place",
    "Open",
    "Close",
    "Toggle",
    "Observe",
    "MoveForward",
    "TaskCompleted",
)
"""Every verb of the action space, in the paper's order."""

NO_ARG_VERBS: frozenset[str] = frozenset({"Observe", "MoveForward", "TaskCompleted"})
"""Verbs that take no argument; every other verb takes exactly one."""

OBJECT_TYPES: tuple[str, ...] = tuple(
    sorted(
        {
            "AlarmClock", "AluminumFoil", "Apple", "AppleSliced", "ArmChair", "BaseballBat",
            "BasketBall", "Bathtub", "BathtubBasin", "Bed", "Blinds", "Book", "Boots", "Bottle",
            "Bowl", "Box", "Bread", "BreadSliced", "ButterKnife", "CD", "Cabinet", "Candle",
            "CellPhone", "Chair", "Cloth", "CoffeeMachine", "CoffeeTable", "CounterTop",
            "CreditCard", "Cup", "Curtains", "Desk", "DeskLamp", "Desktop", "DiningTable",
            "DishSponge", "DogBed", "Drawer", "Dresser", "Dumbbell", "Egg", "EggCracked",
            "Faucet", "Floor", "FloorLamp", "Footstool", "Fork", "Fridge", "GarbageBag",
            "GarbageCan", "HandTowel", "HandTowelHolder", "HousePlant", "Kettle", "KeyChain",
            "Knife", "Ladle", "Laptop", "LaundryHamper", "Lettuce", "LettuceSliced",
            "LightSwitch", "Microwave", "Mirror", "Mug", "Newspaper", "Ottoman", "Painting",
            "Pan", "PaperTowelRoll", "Pen", "Pencil", "PepperShaker", "Pillow", "Plate",
            "Plunger", "Poster", "Pot", "Potato", "PotatoSliced", "RemoteControl", "RoomDecor",
            "Safe", "SaltShaker", "ScrubBrush", "Shelf", "ShelvingUnit", "ShowerCurtain",
            "ShowerDoor", "ShowerGlass", "ShowerHead", "SideTable", "Sink", "SinkBasin",
            "SoapBar", "SoapBottle", "Sofa", "Spatula", "Spoon", "SprayBottle", "Statue",
            "Stool", "StoveBurner", "StoveKnob", "TVStand", "TableTopDecor", "TargetCircle",
            "TeddyBear", "Television", "TennisRacket", "TissueBox", "Toaster", "Toilet",
            "ToiletPaper", "ToiletPaperHanger", "Tomato", "TomatoSliced", "Towel",
            "TowelHolder", "VacuumCleaner", "Vase", "Watch", "WateringCan", "Window",
            "WineBottle",
        }
    )
)
"""The AI2-THOR object types (CamelCase), sorted; the default set of known arguments."""

HistoryActions = Literal["attempted", "executed"]
"""What an action history ``h_t`` lists: every action tried, rejected ones too, or only the executed ones."""
HISTORY_ACTIONS: tuple[str, ...] = get_args(HistoryActions)
"""The :data:`HistoryActions` values, the default (``attempted``) first."""

# The markers of Embodied-Reasoner's turn text, here so that its reader (svll.data) and the
# simulator's writer (svll.sim.generate) share them without the simulator importing svll.data.
IMAGE_TAG = "<image>"
"""Where a user turn of an Embodied-Reasoner record takes its next image."""
FEEDBACK_TAG = "<|feedback|>"
"""Marks a user turn answering a failed action: that action is neither a step nor in any history."""

# Verb -> Embodied-Reasoner phrase (the form we emit).
_ER_PHRASE: dict[str, str] = {
    "Navigate": "navigate to",
    "Pick": "pickup",
    "Place": "put in",
    "Open": "open",
    "Close": "close",
    "Toggle": "toggle",
    "Observe": "observe",
    "MoveForward": "move forward",
    "TaskCompleted": "end",
}

ACTION_VERBS_HELP: str = "\n".join(
    [
        "Available actions (choose exactly one per step; <Object> is an object type such as "
        "CounterTop or Apple):",
        "Navigate(<Object>): move to the object.",
        "Pick(<Object>): pick up the object.",
        "Place(<Object>): put the held item into or onto the object.",
        "Open(<Object>): open the object (a container); its inside becomes visible.",
        "Close(<Object>): close the object.",
        "Toggle(<Object>): switch the object on or off.",
        "Observe(): look to the left, right and rear.",
        "MoveForward(): move forward to see more clearly.",
        "TaskCompleted(): declare the task done.",
    ]
)
"""Short description of the action vocabulary, for a system prompt."""

_ARG_RE = re.compile(r"^[A-Za-z][A-Za-z0-9]*$")
_VERB_KEY: dict[str, str] = {v.lower(): v for v in VERBS}
_DECISION_RE = re.compile(r"<\s*decision\s*making\s*>(.*?)<\s*/\s*decision\s*making\s*>", re.I | re.S)
# One or two words then a parenthesised argument list: "Navigate(X)", "Move Forward ( )".
_CANON_RE = re.compile(r"([A-Za-z]+)(?:[ \t_]+([A-Za-z]+))?[ \t]*\(([^()]*)\)")
# Embodied-Reasoner phrases; longest alternatives first ("put in" before "put").
_ER_VERB_RE = (
    r"(?P<verb>navigate\s*to|navigate|pick\s*up|put\s+in(?=\s)|put|open|close|toggle"
    r"|observe|move\s*forward|end)"
)
_ER_FULL_RE = re.compile(rf"^{_ER_VERB_RE}(?:\s+(?P<arg>.*?))?$", re.I | re.S)
_ER_ANY_RE = re.compile(rf"\b{_ER_VERB_RE}\b", re.I)
_ER_VERB_MAP: dict[str, str] = {
    "navigateto": "Navigate",
    "navigate": "Navigate",
    "pickup": "Pick",
    "putin": "Place",
    "put": "Place",
    "open": "Open",
    "close": "Close",
    "toggle": "Toggle",
    "observe": "Observe",
    "moveforward": "MoveForward",
    "end": "TaskCompleted",
}
_STRIP_CHARS = " \t\r\n\"'`.,;:!?*[]{}<>"
_ARTICLES_RE = re.compile(r"^(?:the|a|an)\s+", re.I)
_CLOSE_CUTOFF = 0.85


@dataclass(frozen=True)
class Action:
    """One planner action: a verb and at most one CamelCase object-type argument.

    Args:
        verb: one of :data:`VERBS`.
        arg: the object type for verbs that take one; ``None`` for ``Observe``,
            ``MoveForward`` and ``TaskCompleted``.

    Raises:
        ActionParseError: unknown verb, wrong arity, or an argument that is not a single
            CamelCase identifier.
    """

    verb: str
    arg: str | None = None

    def __post_init__(self) -> None:
        if self.verb not in VERBS:
            raise ActionParseError(f"unknown verb {self.verb!r}; expected one of {', '.join(VERBS)}")
        if self.verb in NO_ARG_VERBS:
            if self.arg is not None:
                raise ActionParseError(f"{self.verb} takes no argument, got {self.arg!r}")
            return
        if self.arg is None:
            raise ActionParseError(f"{self.verb} needs exactly one argument (an object type)")
        if not isinstance(self.arg, str) or not _ARG_RE.match(self.arg):
            raise ActionParseError(
                f"{self.verb} argument must be one CamelCase object type, got {self.arg!r}"
            )

    @property
    def text(self) -> str:
        """The canonical text, e.g. ``Navigate(CounterTop)`` or ``Observe()``."""
        return f"{self.verb}({self.arg or ''})"

    def __str__(self) -> str:
        return self.text

    @classmethod
    def from_text(cls, text: str, known_objects: Iterable[str] | None = None) -> Action:
        """Strictly parse ``text`` (see :func:`parse_action`).

        Args:
            text: canonical or Embodied-Reasoner action text.
            known_objects: the allowed argument types; defaults to :data:`OBJECT_TYPES`.

        Returns:
            The action.

        Raises:
            ActionParseError: the text holds no valid action.
        """
        return parse_action(text, known_objects)


def _object_index(known_objects: Iterable[str] | None) -> tuple[tuple[str, ...], dict[str, str]]:
    known = OBJECT_TYPES if known_objects is None else tuple(known_objects)
    try:
        return known, _cached_index(known)
    except TypeError:  # an unhashable entry: let the check below name it
        return known, _build_index(known)


@functools.lru_cache(maxsize=64)
def _cached_index(known: tuple[str, ...]) -> dict[str, str]:
    # Environments parse every step against the same object set; build its index once.
    return _build_index(known)


def _build_index(known: tuple[str, ...]) -> dict[str, str]:
    index: dict[str, str] = {}
    for name in known:
        if not isinstance(name, str):
            raise ActionParseError(f"known_objects must hold strings, got {name!r}")
        index.setdefault(_squash(name), name)
    return index


def _squash(text: str) -> str:
    return re.sub(r"[\s_\-]+", "", text).lower()


def _resolve_object(raw: str, known: tuple[str, ...], index: dict[str, str]) -> str | None:
    """Map ``raw`` onto a known type: exact, then case/space-insensitive, then close match."""
    arg = raw.strip(_STRIP_CHARS)
    arg = arg.split("|", 1)[0].strip(_STRIP_CHARS)  # AI2-THOR instance ids: "Mug|+01.0|..."
    arg = _ARTICLES_RE.sub("", arg)
    if not arg:
        return None
    if arg in known:
        return arg
    key = _squash(arg)
    if key in index:
        return index[key]
    if len(key) < 4:  # short words are too easy to confuse ("pen"/"pan"/"pot")
        return None
    scored = sorted(
        ((difflib.SequenceMatcher(None, key, cand).ratio(), cand) for cand in index),
        reverse=True,
    )
    if not scored or scored[0][0] < _CLOSE_CUTOFF:
        return None
    if len(scored) > 1 and scored[1][0] == scored[0][0]:
        return None  # ambiguous: two types equally close
    return index[scored[0][1]]


def _make(verb: str, raw_arg: str | None, known: tuple[str, ...], index: dict[str, str]) -> Action:
    raw_arg = (raw_arg or "").strip(_STRIP_CHARS)
    if verb in NO_ARG_VERBS:
        if raw_arg:
            raise ActionParseError(f"{verb} takes no argument, got {raw_arg!r}")
        return Action(verb)
    if not raw_arg:
        raise ActionParseError(f"{verb} needs an object argument")
    obj = _resolve_object(raw_arg, known, index)
    if obj is None:
        raise ActionParseError(f"unknown object {raw_arg!r} for {verb}")
    return Action(verb, obj)


def _parse_er_full(text: str, known: tuple[str, ...], index: dict[str, str]) -> Action | None:
    """Parse ``text`` as exactly one Embodied-Reasoner phrase; None if it is not one."""
    m = _ER_FULL_RE.match(text.strip().strip(_STRIP_CHARS))
    if m is None:
        return None
    verb = _ER_VERB_MAP[_squash(m.group("verb"))]
    return _make(verb, m.group("arg"), known, index)


def _parse_canonical(text: str, known: tuple[str, ...], index: dict[str, str]) -> Action | None:
    """The last ``Verb(arg)`` with a known verb in ``text``; None if there is none."""
    found: Action | None = None
    error: ActionParseError | None = None
    for m in _CANON_RE.finditer(text):
        w1, w2, arg = m.group(1), m.group(2), m.group(3)
        candidates = [w1 + w2, w2] if w2 else [w1]
        for cand in candidates:
            verb = _VERB_KEY.get(cand.lower())
            if verb is None:
                continue
            try:
                found, error = _make(verb, arg, known, index), None
            except ActionParseError as exc:
                found, error = None, exc
            break
    if error is not None:
        raise error
    return found


def _parse_er_anywhere(text: str, known: tuple[str, ...], index: dict[str, str]) -> Action | None:
    """The last Embodied-Reasoner phrase inside free text; None if there is none."""
    found: Action | None = None
    error: ActionParseError | None = None
    for m in _ER_ANY_RE.finditer(text):
        verb = _ER_VERB_MAP[_squash(m.group("verb"))]
        rest = text[m.end():]
        if verb in NO_ARG_VERBS:
            # "end" is an ordinary English word: count it only as the text's last word.
            if verb == "TaskCompleted" and rest.strip(_STRIP_CHARS):
                continue
            found, error = Action(verb), None
            continue
        words = re.findall(r"[A-Za-z][A-Za-z0-9|+\-.]*", rest)[:4]
        obj = None
        for n in range(len(words), 0, -1):  # longest run of words naming a known type
            obj = _resolve_object(" ".join(words[:n]), known, index)
            if obj is not None:
                break
        if obj is not None:
            found, error = Action(verb, obj), None
        elif words and found is None:
            error = ActionParseError(f"unknown object {words[0]!r} for {verb}")
    if found is None and error is not None:
        raise error
    return found


def parse_action(text: str, known_objects: Iterable[str] | None = None) -> Action:
    """Strictly parse one action from canonical or Embodied-Reasoner text.

    The content of the last ``<DecisionMaking>`` span is used when present; otherwise the
    last canonical ``Verb(Arg)`` in the text, then the text as one Embodied-Reasoner phrase,
    then the last Embodied-Reasoner phrase inside the text.

    Args:
        text: e.g. ``"Navigate(CounterTop)"``, ``"navigate to counter top"``,
            ``"I will look. <DecisionMaking>observe</DecisionMaking>"``.
        known_objects: the allowed argument types; defaults to :data:`OBJECT_TYPES`.

    Returns:
        The action, with its argument mapped onto a known type.

    Raises:
        ActionParseError: not a string, no action found, unknown verb, wrong arity, or
            unknown object.
    """
    if not isinstance(text, str):
        raise ActionParseError(f"action text must be a string, got {type(text).__name__}")
    known, index = _object_index(known_objects)
    spans = _DECISION_RE.findall(text)
    if spans:
        body = spans[-1].strip()
        if not body:
            raise ActionParseError("empty <DecisionMaking> span")
        action = _parse_canonical(body, known, index) or _parse_er_full(body, known, index)
        if action is None:
            raise ActionParseError(f"unknown action {body!r} in <DecisionMaking> span")
        return action
    action = _parse_canonical(text, known, index)
    if action is None:
        action = _parse_er_full(text, known, index) if text.strip() else None
    if action is None:
        action = _parse_er_anywhere(text, known, index)
    if action is None:
        shown = text if len(text) <= 80 else text[:77] + "..."
        raise ActionParseError(f"no action found in {shown!r}")
    return action


def parse_action_lenient(text: str, known_objects: Iterable[str] | None = None) -> Action | None:
    """Parse like :func:`parse_action`, but a text holding no valid action is ``None`` (an invalid action).

    Only the parser's own :class:`~svll.errors.ActionParseError` becomes ``None``; any other exception
    (a bug) propagates.

    Args:
        text: the action text (e.g. a policy's output).
        known_objects: the allowed argument types; defaults to :data:`OBJECT_TYPES`.

    Returns:
        The action, or ``None`` when ``text`` holds no valid action.

    Raises:
        ActionTypeError: ``text`` is not a string (a non-string policy output is an error, not an
            invalid action).
    """
    if not isinstance(text, str):
        raise ActionTypeError(f"action text must be a string, got {type(text).__name__}")
    try:
        return parse_action(text, known_objects)
    except ActionParseError:
        return None


def to_embodied_reasoner(action: Action) -> str:
    """Write ``action`` as an Embodied-Reasoner phrase (``Place`` becomes ``put in X``).

    Args:
        action: the action.

    Returns:
        e.g. ``"navigate to CounterTop"``, ``"observe"``, ``"end"``.
    """
    phrase = _ER_PHRASE[action.verb]
    return phrase if action.arg is None else f"{phrase} {action.arg}"


def from_embodied_reasoner(s: str, known_objects: Iterable[str] | None = None) -> Action:
    """Parse exactly one Embodied-Reasoner phrase (any case and spacing).

    Args:
        s: e.g. ``"navigate to countertop"``, ``"pickup  Apple"``, ``"put Fridge"``, ``"end"``;
            a ``<DecisionMaking>`` wrapper is allowed.
        known_objects: the allowed argument types; defaults to :data:`OBJECT_TYPES`.

    Returns:
        The action.

    Raises:
        ActionParseError: ``s`` is not one Embodied-Reasoner phrase or names an unknown object.
    """
    if not isinstance(s, str):
        raise ActionParseError(f"action text must be a string, got {type(s).__name__}")
    known, index = _object_index(known_objects)
    spans = _DECISION_RE.findall(s)
    body = spans[-1] if spans else s
    action = _parse_er_full(body, known, index)
    if action is None:
        raise ActionParseError(f"not an Embodied-Reasoner action: {body.strip()!r}")
    return action


# --- Embodied-Reasoner's object matcher ---------------------------------------------------------------

ER_MATCH_CUTOFF = 0.5
"""The least score (0-1) at which :func:`match_er_object` takes a room object for a description."""

_CAMEL_RE = re.compile(r"[A-Z]+(?![a-z])|[A-Z]?[a-z]+|[0-9]+")
_ER_VERB_PREFIX_RE = re.compile(rf"^\s*{_ER_VERB_RE}\b", re.I)
_STOP_WORDS = frozenset({"the", "a", "an", "to", "of", "on", "in", "into", "onto", "at", "and", "with", "from"})


def _words(text: str) -> list[str]:
    """Lower-case words of ``text``, CamelCase split, digits and a plural ``s`` dropped."""
    out = []
    for chunk in re.findall(r"[A-Za-z0-9]+", text):
        for w in _CAMEL_RE.findall(chunk):
            w = w.lower()
            if w.isdigit() or w in _STOP_WORDS:
                continue
            if len(w) > 3 and w.endswith("s") and not w.endswith("ss"):
                w = w[:-1]
            out.append(w)
    return out


def _match_score(item: str, words: list[str], candidate: str) -> float:
    cand_words = _words(candidate)
    squashed, cand = "".join(words), "".join(cand_words)
    if not squashed or not cand:
        return 0.0
    if squashed == cand:
        return 1.0
    shared = len(set(words) & set(cand_words))
    overlap = shared / len(set(words) | set(cand_words))
    ratio = difflib.SequenceMatcher(None, squashed, cand).ratio()
    if cand in squashed or squashed in cand:  # "kitchen counter top" holds "countertop"
        ratio = max(ratio, min(len(cand), len(squashed)) / max(len(cand), len(squashed)) + 0.25)
    return max(overlap, ratio) if shared else ratio * 0.9


def match_er_object(description: str, room_objects: Iterable[str]) -> str | None:
    """The room object an Embodied-Reasoner action names, as its evaluator resolves it.

    Embodied-Reasoner's evaluator (``macth_action_item`` in ``evaluate/utils.py``) takes the action's
    last word when it is, exactly, one of the room's object types; otherwise it asks an embedding server
    for the room object closest to the whole description, which answers ``"No Suitable Object"`` when
    none is close. That server is not part of the evaluator, so svll replaces it with this deterministic
    string matcher, which agrees with it wherever the description names a type up to case, spacing,
    plural, an instance number (``shelf24``) or an objectId (``Mug|+01|...``), and differs from it on
    paraphrases (``"the kitchen counter"`` is CounterTop here only because the words overlap; an
    embedding model may also map synonyms with no shared letters, such as ``"fridge"`` for a
    ``Refrigerator``).

    The rule, in order: the last word exactly; the text after the verb phrase exactly, then without
    case, spaces, digits or a plural; then the best-scoring room object, a score being the larger of
    the word overlap (Jaccard over CamelCase-split, lower-case words) and the letter similarity
    (``difflib`` ratio of the squashed words, raised when one contains the other), at least
    :data:`ER_MATCH_CUTOFF`; ties go to the object listed first.

    Args:
        description: the action text, e.g. ``"navigate to the kitchen counter"`` or ``"pickup shelf24"``.
        room_objects: the room's object types, in the evaluator's order.

    Returns:
        The matched room object, or ``None`` (Embodied-Reasoner's ``"No Suitable Object"``).
    """
    objects = list(dict.fromkeys(o for o in room_objects if isinstance(o, str) and o))
    if not isinstance(description, str) or not objects:
        return None
    text = description.strip()
    parts = text.split(" ")
    if parts and parts[-1].strip() in objects:
        return parts[-1].strip()
    item = _ER_VERB_PREFIX_RE.sub("", text, count=1).strip(_STRIP_CHARS)
    item = item.split("|", 1)[0].strip(_STRIP_CHARS)
    if item in objects:
        return item
    words = _words(item)
    if not words:
        return None
    best, best_score = None, 0.0
    for obj in objects:
        score = _match_score(item, words, obj)
        if score > best_score:
            best, best_score = obj, score
    return best if best_score >= ER_MATCH_CUTOFF else None


def er_key_actions(metadata_actions: Iterable[Any]) -> list[str]:
    """Embodied-Reasoner's key actions of a task: ``"<action> <objectType>"`` stripped, for each entry of its
    ``task_metadata.actions`` (as its evaluator builds them: ``"navigate to CounterTop"``, ``"put Fridge"``,
    ``"end"``); an entry written as a string is its own key, stripped.

    Raises:
        DataError: an entry that is neither a string nor an object with an ``action`` string (its field
            names the entry).
    """
    keys: list[str] = []
    for i, a in enumerate(metadata_actions):
        if isinstance(a, str):
            keys.append(a.strip())
        elif isinstance(a, Mapping) and isinstance(a.get("action"), str):
            obj = a.get("objectType")
            keys.append(f"{a['action']} {obj if isinstance(obj, str) else ''}".strip())
        else:
            raise DataError(f"expected an object with an 'action' string, got {a!r}",
                            field=f"task_metadata.actions[{i}]")
    return keys
