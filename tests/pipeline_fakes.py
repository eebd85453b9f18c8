"""A runner of small steps without torch, for the scheduler's tests: workers rebuild it by name
(``pipeline_fakes:fake_runner``) from the same sys.path as the test."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from svll.errors import DataError
from svll.pipeline.jobs import ParallelStepRunner
from svll.pipeline.steps import PipelineStep, RunLayout, WorkerSpec

# name -> (deps, seconds asleep)
STEPS: dict[str, tuple[tuple[str, ...], float]] = {
    "a": ((), 0.8), "b": ((), 0.8), "c": (("a", "b"), 0.0), "d": (("a",), 0.0), "e": (("d",), 0.0),
}


class FakeRunner(ParallelStepRunner):
    """Steps ``a``, ``b`` (independent), ``c`` (reads both), ``d`` (reads ``a``), ``e`` (reads ``d``); ``payload`` may make one fail
    (``fail``: its name; ``kind``: ``svll`` for bad input, ``bug`` for a ZeroDivisionError) or sleep longer."""

    def __init__(self, payload: dict[str, Any], echo=print, jobs: int = 1) -> None:
        self.payload = payload
        root = Path(payload["root"])
        steps = []
        for name, (deps, sleep) in STEPS.items():
            sleep = payload.get("sleep", {}).get(name, sleep)
            out = root / f"{name}.txt"
            steps.append(PipelineStep(name, deps, {"name": name, **payload.get("config", {})},
                                      self._runner(name, deps, sleep, out), (out,), (out,)))
        super().__init__(RunLayout(root), steps, echo, jobs=jobs)

    def _runner(self, name: str, deps: tuple[str, ...], sleep: float, out: Path):
        def run(resume: bool) -> dict[str, Any]:
            start = time.time()
            (self.layout.root / f"{name}.pid").write_text(str(os.getpid()))
            print(f"{name} says hello", flush=True)
            sys.stdout.write(f"{name} part one, ")  # a line written in two pieces stays one line
            sys.stdout.flush()
            time.sleep(sleep / 2)
            sys.stdout.write("part two\n")
            print(f"{name} warns", file=sys.stderr, flush=True)
            for i in range(50):
                print(f"{name} line {i}", flush=True)
            time.sleep(sleep / 2)
            if self.payload.get("fail") == name:
                if self.payload.get("kind") == "bug":
                    return {"x": 1 / 0}
                raise DataError("bad value", file="in.json", record=3)
            text = "+".join([name, *(Path(self.layout.root / f"{d}.txt").read_text() for d in deps)])
            out.write_text(text)
            times = self.layout.root / "times"
            times.mkdir(exist_ok=True)
            (times / f"{name}.json").write_text(json.dumps({"pid": os.getpid(), "start": start, "end": time.time()}))
            return {"line": text, "text": text}

        return run

    def worker_spec(self) -> WorkerSpec:
        return WorkerSpec("pipeline_fakes:fake_runner", self.payload)


def fake_runner(payload: dict[str, Any]) -> FakeRunner:
    return FakeRunner(payload)
