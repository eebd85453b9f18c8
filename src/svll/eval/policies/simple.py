"""Policies without a model: the environment's expert, a uniform random policy, and a user's own function."""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import random
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

from svll.errors import ActionTypeError, SvllError
from svll.eval.policies.base import PolicyInput
from svll.eval.policies.grammar import action_strings

__all__ = ["CallablePolicy", "ExpertPolicy", "RandomPolicy", "load_callable"]


class ExpertPolicy:
    """The environment's expert (the only policy that sees the oracle).

    Args:
        name: the policy's name in results.
        memory: ``"full"``: the oracle's ``expert_action``, which remembers everything the agent has
            seen; ``"history"``: its ``history_expert_action``, the expert with exactly a trained
            policy's inputs (the current frames and the action list), a reference for how much of
            the world can be solved without remembering frames.
    """

    uses_oracle = True

    def __init__(self, name: str = "expert", memory: Literal["full", "history"] = "full") -> None:
        if memory not in ("full", "history"):
            raise SvllError(f"expert memory must be 'full' or 'history', got {memory!r}")
        self.name = name
        self.memory = memory

    def act(self, inputs: Sequence[PolicyInput]) -> list[str]:
        out = []
        for inp in inputs:
            if inp.oracle is None:
                raise SvllError("the expert policy needs the environment's oracle")
            if self.memory == "full":
                out.append(inp.oracle.expert_action)
                continue
            action = inp.oracle.history_expert_action(inp.history)
            if action is None:
                raise SvllError(
                    f"policy {self.name!r}: this environment's oracle has no history-only expert "
                    "(only the built-in simulator has one)"
                )
            out.append(action)
        return out


class RandomPolicy:
    """Uniform over the action grammar (every verb with every known type, and the no-argument verbs).

    Each step draws from its own generator, seeded by ``(seed, episode_id, step)``, so an episode's
    actions do not depend on which other episodes share its batch.
    """

    uses_oracle = False

    def __init__(self, seed: int = 0, name: str = "random") -> None:
        self.seed = seed
        self.name = name
        self._grammar: dict[tuple[str, ...], list[str]] = {}

    def act(self, inputs: Sequence[PolicyInput]) -> list[str]:
        out = []
        for inp in inputs:
            choices = self._grammar.get(inp.known_objects)
            if choices is None:
                choices = self._grammar[inp.known_objects] = action_strings(inp.known_objects)
            # str seeds are hashed with SHA-512 by random.Random, not with the per-process string hash.
            rng = random.Random(f"{self.seed}|{inp.episode_id}|{inp.step}")
            out.append(choices[rng.randrange(len(choices))])
        return out


def load_callable(spec: str) -> Callable[..., Any]:
    """Load ``path/to/file.py:function`` or ``package.module:function``.

    Raises:
        SvllError: the file or module cannot be imported, or has no such callable.
    """
    target, sep, attr = spec.rpartition(":")
    if not sep or not target or not attr:
        raise SvllError(f"policy {spec!r}: expected 'file.py:function' or 'module.name:function'")
    if target.endswith(".py") or "/" in target or "\\" in target:
        path = Path(target).expanduser()
        if not path.is_file():
            raise SvllError(f"policy {spec!r}: no file {str(path)!r}")
        mod_name = "svll_user_policy_" + hashlib.sha1(str(path.resolve()).encode()).hexdigest()[:12]
        module_spec = importlib.util.spec_from_file_location(mod_name, path)
        if module_spec is None or module_spec.loader is None:
            raise SvllError(f"policy {spec!r}: cannot import {str(path)!r}")
        module = importlib.util.module_from_spec(module_spec)
        sys.modules[mod_name] = module
        try:
            module_spec.loader.exec_module(module)
        except Exception as exc:
            del sys.modules[mod_name]
            raise SvllError(f"policy {spec!r}: importing {str(path)!r} failed: {exc!r}") from exc
    else:
        try:
            module = importlib.import_module(target)
        except ImportError as exc:
            raise SvllError(f"policy {spec!r}: cannot import module {target!r}: {exc}") from exc
    fn = getattr(module, attr, None)
    if not callable(fn):
        raise SvllError(f"policy {spec!r}: {target!r} has no callable {attr!r}")
    return fn


class CallablePolicy:
    """A user's planner ``fn(images: list[PIL.Image.Image], task: str, history: list[str]) -> str``.

    It is called once per live episode per step, with copies of the history (so it cannot change the
    runner's). A return value that is not a string is an error (:class:`~svll.errors.ActionTypeError`), never
    an invalid action.
    """

    uses_oracle = False

    def __init__(self, fn: Callable[..., Any], name: str) -> None:
        self.fn = fn
        self.name = name

    def act(self, inputs: Sequence[PolicyInput]) -> list[str]:
        out = []
        for inp in inputs:
            result = self.fn(list(inp.images), inp.task, list(inp.history))
            if not isinstance(result, str):
                raise ActionTypeError(f"policy {self.name!r} returned a {type(result).__name__}, not an action text "
                                      f"(a string), for episode {inp.episode_id!r} step {inp.step}")
            out.append(result)
        return out
