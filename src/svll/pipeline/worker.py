"""A worker process of a parallel run (``python -m svll.pipeline.worker``, started by :mod:`svll.pipeline.jobs`).

It reads JSON lines on stdin: first the :class:`~svll.pipeline.steps.WorkerSpec` (``factory``,
``payload``, ``threads``), then one ``{"step", "resume", "check"}`` a step. It rebuilds the runner once,
and for each step writes the control line ``step NAME`` on stdout and stderr, runs the step and writes
``result JSON`` on stdout (``ok``, ``summary`` and ``seconds``, or ``message``, ``type``, ``svll_error``
and ``traceback``). It exits when stdin closes or when the process that started it is gone.
"""

from __future__ import annotations

import importlib
import json
import os
import sys
import threading
import time
import traceback
from collections.abc import Callable
from typing import Any

from svll.errors import SvllError
from svll.pipeline.jobs import CONTROL
from svll.pipeline.steps import StepRunner, fingerprint

__all__ = ["main"]

PARENT_POLL_S = 1.0


def _watch_parent(parent: int) -> None:
    """Exit at once when the process that started this one is gone (killed: nobody reads the output)."""
    while True:
        time.sleep(PARENT_POLL_S)
        if os.getppid() != parent:
            os._exit(1)


def _control(kind: str, text: str, *, stderr: bool = True) -> None:
    sys.stderr.flush()  # what the step wrote comes before the line that ends it
    sys.stdout.write(f"{CONTROL}{kind} {text}\n")
    sys.stdout.flush()
    if stderr:
        sys.stderr.write(f"{CONTROL}{kind} {text}\n")
        sys.stderr.flush()


def _factory(name: str) -> Callable[[dict[str, Any]], StepRunner]:
    module, _, function = name.partition(":")
    return getattr(importlib.import_module(module), function)  # type: ignore[no-any-return]


def _run(runner: StepRunner, command: dict[str, Any]) -> dict[str, Any]:
    name = command["step"]
    steps = {s.name: s for s in runner.steps}
    try:
        step = steps.get(name)
        if step is None:
            raise SvllError(f"this worker's runner has no step {name!r}")
        if fingerprint(name, step.config, {}) != command["check"]:
            raise SvllError("the worker resolved another config for this step than the pipeline did "
                            "(a stage YAML changed during the run?)")
        t0 = time.perf_counter()
        summary = step.run(bool(command["resume"]))
        seconds = time.perf_counter() - t0
        json.dumps(summary)  # JSON-able, or an error of this step
        return {"step": name, "ok": True, "summary": summary, "seconds": seconds}
    except Exception as exc:  # every failure goes back to the scheduler, which names the step
        return {"step": name, "ok": False, "svll_error": isinstance(exc, SvllError), "type": type(exc).__name__,
                "message": str(exc), "traceback": traceback.format_exc()}


def main() -> int:
    """Serve steps until stdin closes."""
    from svll.progress import quiet_library_bars

    threading.Thread(target=_watch_parent, args=(os.getppid(),), daemon=True).start()
    quiet_library_bars()  # stderr is a pipe: no redrawing bars
    spec = json.loads(sys.stdin.readline())
    if spec.get("threads") is not None:
        import torch

        torch.set_num_threads(int(spec["threads"]))
    runner = _factory(spec["factory"])(spec["payload"])
    for line in sys.stdin:
        if not line.strip():
            continue
        command = json.loads(line)
        _control("step", command["step"])
        result = _run(runner, command)
        _control("result", json.dumps(result), stderr=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
