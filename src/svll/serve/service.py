"""The planner service: checks a request, batches it, answers with the next action (no HTTP here)."""

from __future__ import annotations

import time
import uuid
from collections.abc import Mapping
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass, field
from typing import Any

from svll.actions import OBJECT_TYPES, parse_action_lenient
from svll.data.prompts import FAILED_MARK
from svll.errors import ActionTypeError, SvllError
from svll.serve.batcher import Batcher, BatchSettings
from svll.serve.requests import HTTPError, ServeLimits, decode_image, parse_user_text


@dataclass
class PlannerService:
    """The endpoints' logic, independent of HTTP (see the module docstring).

    Args:
        policy: any svll policy except the expert (``act(list[PolicyInput]) -> list[str]``).
        objects: the object types of the action grammar (requests to ``/v1/plan`` may name their own).
        limits: request limits.
        batching: batching settings.
        model_name: the name reported in replies (default: the policy's name).
    """

    policy: Any
    objects: tuple[str, ...] = OBJECT_TYPES
    limits: ServeLimits = field(default_factory=ServeLimits)
    batching: BatchSettings = field(default_factory=BatchSettings)
    model_name: str | None = None

    def __post_init__(self) -> None:
        if getattr(self.policy, "uses_oracle", False):
            raise SvllError("the expert policy reads the environment's oracle; it cannot be served")
        self.model_name = self.model_name or str(getattr(self.policy, "name", "svll"))
        self.batcher = Batcher(self.policy.act, self.batching)
        self.started = time.time()

    def close(self) -> None:
        """Stop the batch worker."""
        self.batcher.close()

    # -- requests --

    def _text(self, value: Any, name: str, limit: int) -> str:
        if not isinstance(value, str) or not value.strip():
            raise HTTPError(400, f"'{name}' must be a non-empty string")
        if len(value) > limit:
            raise HTTPError(400, f"'{name}' is longer than {limit} characters")
        return value

    def _history(self, items: Any, objects: tuple[str, ...]) -> tuple[list[str], tuple[int, ...]]:
        """The canonical actions and the indices of those marked failed (an item ending in ``" (failed)"``)."""
        if items is None:
            return [], ()
        if not isinstance(items, list) or not all(isinstance(h, str) for h in items):
            raise HTTPError(400, "'history' must be a list of action strings")
        if len(items) > self.limits.max_history:
            raise HTTPError(400, f"'history' holds more than {self.limits.max_history} actions")
        out, failed, mark = [], [], FAILED_MARK.strip()
        for i, text in enumerate(items):
            if text.rstrip().endswith(mark):
                failed.append(i)
                text = text.rstrip()[: -len(mark)]
            action = parse_action_lenient(text, objects)
            if action is None:
                raise HTTPError(400, f"history[{i}] is not an action over the served object types: {text[:80]!r}")
            out.append(action.text)
        return out, tuple(failed)

    def _images(self, refs: Any) -> list[Any]:
        if not isinstance(refs, list) or not refs:
            raise HTTPError(400, f"the planner needs 1 to {self.limits.max_images} images")
        if len(refs) > self.limits.max_images:
            raise HTTPError(413, f"{len(refs)} images; at most {self.limits.max_images} a request")
        return [decode_image(r, self.limits) for r in refs]

    def _act(self, images: list[Any], task: str, history: tuple[list[str], tuple[int, ...]],
             objects: tuple[str, ...]) -> str:
        from svll.eval.policies.base import InfraFailure, PolicyInput

        actions, failed = history
        inp = PolicyInput(images=images, task=task, history=actions, known_objects=objects, step=len(actions),
                          history_failed=failed)
        future = self.batcher.submit(inp, key=objects)
        try:
            out = future.result(timeout=self.batching.timeout_s)
        except FutureTimeout:
            raise HTTPError(504, "the planner did not answer in time", "server_error") from None
        except Exception as exc:  # noqa: BLE001 - a policy failure is the server's, not the client's
            raise HTTPError(500, f"the planner failed: {type(exc).__name__}: {exc}", "server_error") from None
        if isinstance(out, InfraFailure):
            raise HTTPError(502, f"the planner's backend failed: {out.message}", "server_error")
        if not isinstance(out, str):  # a policy's bug, never an invalid action: the handler logs it, a 500
            name = getattr(self.policy, "name", self.model_name)
            raise ActionTypeError(f"the planner's policy {name!r} returned a {type(out).__name__}, not an action "
                                  "text (a string)")
        return out

    def plan(self, body: Mapping[str, Any]) -> dict[str, Any]:
        """``POST /v1/plan``."""
        objects = self.objects
        if body.get("objects") is not None:
            raw = body["objects"]
            if not isinstance(raw, list) or not raw or not all(isinstance(o, str) and o.isidentifier() for o in raw):
                raise HTTPError(400, "'objects' must be a non-empty list of CamelCase object types")
            if len(raw) > 1000:
                raise HTTPError(400, "'objects' holds more than 1000 types")
            objects = tuple(sorted(set(raw)))
        task = self._text(body.get("task"), "task", self.limits.max_task_chars)
        history = self._history(body.get("history"), objects)
        images = self._images(body.get("images"))
        raw_text = self._act(images, task, history, objects)
        action = parse_action_lenient(raw_text, objects)
        return {"action": action.text if action is not None else raw_text, "executable_format": action is not None,
                "raw": raw_text, "model": self.model_name}

    def chat(self, body: Mapping[str, Any]) -> dict[str, Any]:
        """``POST /v1/chat/completions``."""
        if body.get("stream"):
            raise HTTPError(400, "streaming is not supported; send stream=false")
        if body.get("n", 1) != 1:
            raise HTTPError(400, "only n=1 is supported")
        messages = body.get("messages")
        if not isinstance(messages, list) or not messages or not all(isinstance(m, Mapping) for m in messages):
            raise HTTPError(400, "'messages' must be a non-empty list of message objects")
        user = next((m for m in reversed(messages) if m.get("role") == "user"), None)
        if user is None:
            raise HTTPError(400, "no user message")
        content = user.get("content")
        parts = [{"type": "text", "text": content}] if isinstance(content, str) else content
        if not isinstance(parts, list) or not all(isinstance(p, Mapping) for p in parts):
            raise HTTPError(400, "a user message's content must be a string or a list of content parts")
        texts = [p.get("text") for p in parts if p.get("type") == "text"]
        if not all(isinstance(t, str) for t in texts):
            raise HTTPError(400, "a text part needs a string 'text'")
        refs = [p.get("image_url") for p in parts if p.get("type") == "image_url"]
        task, history = parse_user_text("\n".join(texts))  # type: ignore[arg-type]
        task = self._text(task, "task", self.limits.max_task_chars)
        history = self._history(history, self.objects)
        images = self._images(refs)
        text = self._act(images, task, history, self.objects)
        return {
            "id": f"chatcmpl-{uuid.uuid4().hex[:24]}", "object": "chat.completion", "created": int(time.time()),
            "model": self.model_name,
            "choices": [{"index": 0, "message": {"role": "assistant", "content": text}, "finish_reason": "stop"}],
        }

    def health(self) -> dict[str, Any]:
        """``GET /health``."""
        b = self.batcher
        return {"status": "ok", "model": self.model_name, "objects": len(self.objects), "queue": b.waiting,
                "batches": b.batches, "requests": b.requests, "largest_batch": b.largest,
                "uptime_s": round(time.time() - self.started, 1)}

    def models(self) -> dict[str, Any]:
        """``GET /v1/models``."""
        return {"object": "list", "data": [{"id": self.model_name, "object": "model", "created": int(self.started),
                                            "owned_by": "svll"}]}
