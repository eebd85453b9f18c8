"""The ``openai:MODEL`` policy: any OpenAI-compatible chat-completions endpoint (OpenAI, vLLM, ...).

The prompt is the training prompt (:func:`svll.data.prompts.build_messages`, history full unless
``history`` says otherwise) in the chat-completions format, each image a PNG data URL. Requests go
over plain HTTP(S) with the standard library; a connection error, a timeout, 408, 409, 429 or 5xx, and a
reply that is not a chat completion with a message (an HTTP 200 with an error body, no ``choices``, no
``message``, content that is not text) are retried with exponential backoff (``Retry-After`` honoured), up
to ``retries`` more times; at most ``concurrency`` requests are in flight. The reply text goes to the
tolerant action parser unchanged: an empty string from a real chat completion is the model's own answer.

A request that still fails (or fails at once: any other HTTP error) is never the model's answer. With
``on_api_error="raise"`` (default) it stops the run with a :class:`~svll.errors.PolicyApiError` naming the
model, the endpoint, the episode and step, and the reply; with ``"record"`` the policy answers that input
with an :class:`~svll.eval.policies.base.InfraFailure`, and the runner ends the episode as an
infrastructure error, counted apart and never scored.
"""

from __future__ import annotations

import base64
import io
import json
import logging
import os
import time
import urllib.error
import urllib.request
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from svll.config.eval import ON_API_ERROR
from svll.data.prompts import build_messages
from svll.errors import PolicyApiError, SvllError
from svll.eval.policies.base import InfraFailure, PolicyInput, PolicyOptions

__all__ = ["OpenAIPolicy", "image_data_url", "to_chat_messages"]

RETRY_STATUSES = frozenset({408, 409, 429, 500, 502, 503, 504})
MAX_BACKOFF_S = 30.0
BODY_EXCERPT_CHARS = 300
"""How much of a reply's body an error quotes."""

log = logging.getLogger(__name__)


def image_data_url(image: Any) -> str:
    """A PIL image as a ``data:image/png;base64,...`` URL."""
    buf = io.BytesIO()
    image.convert("RGB").save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def to_chat_messages(messages: list[dict[str, Any]], images: list[Any]) -> list[dict[str, Any]]:
    """svll's prompt messages (``{"type": "image"}`` slots) in the chat-completions format, images filled in order."""
    remaining = list(images)
    out = []
    for message in messages:
        parts = []
        for part in message["content"]:
            if part["type"] == "image":
                if not remaining:
                    raise ValueError("more image slots than images")
                parts.append({"type": "image_url", "image_url": {"url": image_data_url(remaining.pop(0))}})
            else:
                parts.append({"type": "text", "text": part["text"]})
        if message["role"] == "system" and all(p["type"] == "text" for p in parts):
            out.append({"role": "system", "content": "\n".join(p["text"] for p in parts)})
        else:
            out.append({"role": message["role"], "content": parts})
    return out


class _NotACompletion(ValueError):
    """A reply that is not a chat completion with a message (the reason)."""


def _reply_text(body: Any) -> str:
    """The first choice's message text (a list of content parts joined; a refusal's text where content is null).

    Raises:
        _NotACompletion: ``body`` is not a chat completion with a message whose content is text.
    """
    if not isinstance(body, dict):
        raise _NotACompletion(f"the reply is a JSON {type(body).__name__}, not an object")
    choices = body.get("choices")
    if not isinstance(choices, list) or not choices:
        raise _NotACompletion("no 'choices'")
    message = choices[0].get("message") if isinstance(choices[0], dict) else None
    if not isinstance(message, dict):
        raise _NotACompletion("no 'message' in choices[0]")
    content = message.get("content")
    if isinstance(content, str):
        return content
    if isinstance(content, list) and all(isinstance(p, dict) and isinstance(p.get("text", ""), str) for p in content):
        return "".join(p.get("text", "") for p in content)
    if content is None and isinstance(message.get("refusal"), str):
        return message["refusal"]  # the model declined: its own answer
    raise _NotACompletion(f"the message's content is {type(content).__name__}, not text")


def _excerpt(raw: bytes | str) -> str:
    text = raw.decode("utf-8", "replace") if isinstance(raw, bytes) else raw
    return text if len(text) <= BODY_EXCERPT_CHARS else text[:BODY_EXCERPT_CHARS] + "..."


class OpenAIPolicy:
    """A chat-completions model as a policy.

    Args:
        model: the model name sent in each request.
        options: ``base_url``, ``api_key_env``, ``timeout``, ``retries``, ``concurrency``, ``on_api_error``,
            ``temperature``, ``max_new_tokens``, ``history``, ``max_history``, ``mark_failed``, ``seed`` are read.
        name: shown in reports (default ``openai:MODEL``).
    """

    uses_oracle = False

    def __init__(self, model: str, options: PolicyOptions | None = None, name: str | None = None) -> None:
        opts = options or PolicyOptions()
        if not model:
            raise SvllError("openai policy: no model name (use openai:MODEL)")
        if opts.on_api_error not in ON_API_ERROR:
            raise SvllError(f"openai policy: on_api_error must be one of {', '.join(ON_API_ERROR)}, "
                            f"got {opts.on_api_error!r}")
        self.model = model
        self.name = name or f"openai:{model}"
        self.url = opts.base_url.rstrip("/") + "/chat/completions"
        self.api_key = os.environ.get(opts.api_key_env) if opts.api_key_env else None
        self.timeout = opts.timeout
        self.retries = max(0, opts.retries)
        self.concurrency = max(1, opts.concurrency)
        self.on_api_error = opts.on_api_error
        self.temperature = opts.temperature
        self.max_tokens = opts.max_new_tokens or 256
        self.history = opts.history or "full"
        self.max_history = opts.max_history
        self.mark_failed = bool(opts.mark_failed)
        self.seed = opts.seed
        self.backoff_s = float(opts.extra.get("backoff_s", 1.0))

    def request_body(self, inp: PolicyInput) -> dict[str, Any]:
        """The JSON body for one input."""
        step = inp.to_step()
        messages = build_messages(step, history=self.history, max_history=self.max_history, include_target=False,
                                  mark_failed=self.mark_failed)
        return {
            "model": self.model,
            "messages": to_chat_messages(messages, list(inp.images)),
            "temperature": self.temperature,
            "max_tokens": self.max_tokens,
            "seed": self.seed,
        }

    def describe(self, inp: PolicyInput) -> str:
        """The request for ``inp`` in words: the policy, the model, the endpoint, the episode and step."""
        where = f", episode {inp.episode_id!r} step {inp.step}" if inp.episode_id else f", step {inp.step}"
        return f"policy {self.name!r} (model {self.model!r} at {self.url}){where}"

    def _post(self, body: dict[str, Any], inp: PolicyInput) -> str:
        """Send one request and return the reply's text, retrying (module docstring).

        Raises:
            PolicyApiError: a non-retried HTTP error, or the last attempt failed; the message names the request.
        """
        data = json.dumps(body).encode("utf-8")
        headers = {"Content-Type": "application/json"}
        if self.api_key:
            headers["Authorization"] = f"Bearer {self.api_key}"
        last_error = ""
        for attempt in range(self.retries + 1):
            delay = min(MAX_BACKOFF_S, self.backoff_s * 2**attempt)
            request = urllib.request.Request(self.url, data=data, headers=headers, method="POST")
            try:
                with urllib.request.urlopen(request, timeout=self.timeout) as response:
                    status, raw = response.status, response.read()
                try:
                    return _reply_text(json.loads(raw.decode("utf-8")))
                except (UnicodeDecodeError, json.JSONDecodeError):
                    last_error = f"HTTP {status} but the reply is not JSON; body: {_excerpt(raw)}"
                except _NotACompletion as exc:
                    last_error = f"HTTP {status} but not a chat completion with a message ({exc}); body: {_excerpt(raw)}"
            except urllib.error.HTTPError as exc:
                last_error = f"HTTP {exc.code}; body: {_excerpt(exc.read())}"
                if exc.code not in RETRY_STATUSES:
                    raise PolicyApiError(f"{self.describe(inp)}: {last_error}") from exc
                retry_after = exc.headers.get("Retry-After") if exc.headers else None
                if retry_after and retry_after.replace(".", "", 1).isdigit():
                    delay = min(MAX_BACKOFF_S, float(retry_after))
            except (urllib.error.URLError, TimeoutError, ConnectionError, OSError) as exc:
                last_error = f"{type(exc).__name__}: {exc}"
            if attempt < self.retries:
                time.sleep(delay)
        raise PolicyApiError(f"{self.describe(inp)}: failed after {self.retries + 1} attempts; last error: {last_error}")

    def _one(self, inp: PolicyInput) -> str | InfraFailure:
        try:
            return self._post(self.request_body(inp), inp)
        except PolicyApiError as exc:
            if self.on_api_error != "record":
                raise
            log.warning("recorded as an infrastructure error, not scored: %s", exc)
            return InfraFailure(str(exc))

    def act(self, inputs: Sequence[PolicyInput]) -> list[str | InfraFailure]:
        """One reply text per input (an :class:`InfraFailure` for a failed request under ``on_api_error="record"``).

        Raises:
            PolicyApiError: a request failed and ``on_api_error`` is ``raise``.
        """
        if len(inputs) <= 1 or self.concurrency == 1:
            return [self._one(inp) for inp in inputs]
        with ThreadPoolExecutor(max_workers=min(self.concurrency, len(inputs))) as pool:
            return list(pool.map(self._one, inputs))
