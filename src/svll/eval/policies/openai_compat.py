"""The ``openai:MODEL`` policy: any OpenAI-compatible chat-completions endpoint (OpenAI, vLLM, ...).

The prompt is the training prompt (:func:`svll.data.prompts.build_messages`, history full unless
``history`` says otherwise) in the chat-completions format, each image a PNG data URL. Requests go
over plain HTTP(S) with the standard library; a connection error, a timeout, 408, 409, 429 or 5xx is
retried with exponential backoff (``Retry-After`` honoured), up to ``retries`` more times; at most
``concurrency`` requests are in flight. The reply text goes to the tolerant action parser unchanged.
"""

from __future__ import annotations

import base64
import io
import json
import os
import time
import urllib.error
import urllib.request
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from svll.data.prompts import build_messages
from svll.errors import SvllError
from svll.eval.policies.base import PolicyInput, PolicyOptions

__all__ = ["OpenAIPolicy", "image_data_url", "to_chat_messages"]

RETRY_STATUSES = frozenset({408, 409, 429, 500, 502, 503, 504})
MAX_BACKOFF_S = 30.0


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


def _reply_text(body: dict[str, Any]) -> str:
    """The first choice's message text; a list of content parts is joined; anything missing is ``""``."""
    try:
        content = body["choices"][0]["message"].get("content")
    except (KeyError, IndexError, TypeError, AttributeError):
        return ""
    if isinstance(content, list):
        return "".join(p.get("text", "") for p in content if isinstance(p, dict))
    return content if isinstance(content, str) else ""


class OpenAIPolicy:
    """A chat-completions model as a policy.

    Args:
        model: the model name sent in each request.
        options: ``base_url``, ``api_key_env``, ``timeout``, ``retries``, ``concurrency``, ``temperature``,
            ``max_new_tokens``, ``history``, ``max_history``, ``mark_failed``, ``seed`` are read.
        name: shown in reports (default ``openai:MODEL``).
    """

    uses_oracle = False

    def __init__(self, model: str, options: PolicyOptions | None = None, name: str | None = None) -> None:
        opts = options or PolicyOptions()
        if not model:
            raise SvllError("openai policy: no model name (use openai:MODEL)")
        self.model = model
        self.name = name or f"openai:{model}"
        self.url = opts.base_url.rstrip("/") + "/chat/completions"
        self.api_key = os.environ.get(opts.api_key_env) if opts.api_key_env else None
        self.timeout = opts.timeout
        self.retries = max(0, opts.retries)
        self.concurrency = max(1, opts.concurrency)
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

    def _post(self, body: dict[str, Any]) -> dict[str, Any]:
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
                    return json.loads(response.read().decode("utf-8"))
            except urllib.error.HTTPError as exc:
                detail = exc.read().decode("utf-8", "replace")[:300]
                last_error = f"HTTP {exc.code}: {detail}"
                if exc.code not in RETRY_STATUSES:
                    raise SvllError(f"{self.url}: {last_error}") from exc
                retry_after = exc.headers.get("Retry-After") if exc.headers else None
                if retry_after and retry_after.replace(".", "", 1).isdigit():
                    delay = min(MAX_BACKOFF_S, float(retry_after))
            except (urllib.error.URLError, TimeoutError, ConnectionError, OSError) as exc:
                last_error = f"{type(exc).__name__}: {exc}"
            except json.JSONDecodeError as exc:
                raise SvllError(f"{self.url}: the reply is not JSON: {exc}") from exc
            if attempt < self.retries:
                time.sleep(delay)
        raise SvllError(f"{self.url}: failed after {self.retries + 1} attempts; last error: {last_error}")

    def _one(self, inp: PolicyInput) -> str:
        return _reply_text(self._post(self.request_body(inp)))

    def act(self, inputs: Sequence[PolicyInput]) -> list[str]:
        if len(inputs) <= 1 or self.concurrency == 1:
            return [self._one(inp) for inp in inputs]
        with ThreadPoolExecutor(max_workers=min(self.concurrency, len(inputs))) as pool:
            return list(pool.map(self._one, inputs))
