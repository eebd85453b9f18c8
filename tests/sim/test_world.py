"""Seeded generation is deterministic (within and across processes); scenes follow the issue's rules."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys

from svll.sim.catalogue import FIXTURES, OBJECTS, RECEPTACLES, SIM_TYPES
from svll.sim.episode import make_instance, run_expert
from svll.sim.render import encode_png, render_views
from svll.sim.tasks import CATEGORIES
from svll.sim.world import SimState

_FINGERPRINT = """
import hashlib, json
from svll.sim.episode import make_instance, run_expert
from svll.sim.render import encode_png, render_views
h = hashlib.sha256()
for seed in range(6):
    for category in ("search", "manipulation", "transport", "composite"):
        inst = make_instance(seed, category)
        ep = run_expert(inst, perturb_rate=0.3)
        h.update(json.dumps([inst.scene.to_dict(), inst.task.instruction, ep.actions]).encode())
        for step in ep.steps[:3]:
            for img in render_views(step.views):
                h.update(encode_png(img))
print(h.hexdigest())
"""


def _episode_digest(seed: int, category: str) -> tuple[str, SimState, list[str], bytes]:
    inst = make_instance(seed, category)
    ep = run_expert(inst, perturb_rate=0.3)
    frames = b"".join(encode_png(img) for s in ep.steps for img in render_views(s.views))
    return json.dumps(inst.scene.to_dict()) + inst.task.instruction, inst.start, ep.actions, frames


def test_same_seed_same_scene_episode_and_image_bytes() -> None:
    for seed, category in [(0, "search"), (5, "transport"), (11, "composite")]:
        a, b = _episode_digest(seed, category), _episode_digest(seed, category)
        assert a == b
    assert _episode_digest(1, "transport")[0] != _episode_digest(2, "transport")[0]


def test_same_seed_same_bytes_across_processes_with_different_string_hashing() -> None:
    def run(hash_seed: str) -> str:
        env = dict(os.environ, PYTHONHASHSEED=hash_seed)
        out = subprocess.run([sys.executable, "-c", _FINGERPRINT], capture_output=True, text=True, env=env, check=True)
        return out.stdout.strip()

    assert run("1") == run("12345")


def test_scene_rules_hold_across_seeds() -> None:
    for seed in range(150):
        for category in CATEGORIES:
            inst = make_instance(seed, category)
            scene, state = inst.scene, inst.start
            assert 6 <= len(scene.receptacles) <= 12
            assert len(set(scene.receptacles)) == len(scene.receptacles)
            assert 3 <= len(scene.objects) <= 8 and len(set(scene.objects)) == len(scene.objects)
            assert 2 <= len(scene.in_sector(0)) <= 4
            assert all(len(scene.in_sector(s)) <= 4 for s in (1, 2, 3))
            for obj, rec in state.location.items():
                assert rec in scene.receptacles and rec in OBJECTS[obj].receptacles
            for fixture, rec in scene.fixtures.items():
                assert rec in scene.receptacles and rec in FIXTURES[fixture].receptacles
            assert state.place is None and state.held is None and state.frame == "entrance"
            assert state.seen == frozenset(scene.in_sector(0))
            assert not inst.task.goal_satisfied(state)
            assert '"' not in inst.task.instruction
            for atom in inst.task.atoms:
                if atom.kind == "on":
                    assert state.is_on[atom.target] is False


def test_what_only_the_image_shows_is_randomised() -> None:
    opened, closed, on, off, exposed, hidden, observe_needed = 0, 0, 0, 0, 0, 0, 0
    for seed in range(200):
        inst = make_instance(seed, "transport")
        opened += sum(inst.start.is_open.values())
        closed += sum(not v for v in inst.start.is_open.values())
        on += sum(inst.start.is_on.values())
        off += sum(not v for v in inst.start.is_on.values())
        exposed += len(inst.scene.exposed)
        hidden += len(inst.scene.objects) - len(inst.scene.exposed)
        observe_needed += "Observe()" in run_expert(inst).actions
    assert min(opened, closed, on, off, exposed, hidden) > 50
    assert 10 < observe_needed < 190  # sometimes what is in view from the entrance suffices


def test_catalogue_types_are_ai2thor_types() -> None:
    from svll.actions import OBJECT_TYPES

    assert set(SIM_TYPES) <= set(OBJECT_TYPES)
    assert len(RECEPTACLES) >= 12 and len(OBJECTS) >= 10
    assert {r for r, t in RECEPTACLES.items() if t.openable} == {"Fridge", "Microwave", "Cabinet", "Drawer", "Safe", "Box"}
    assert {r for r, t in RECEPTACLES.items() if t.toggleable} == {"Microwave", "StoveBurner"}


def test_instances_cover_every_phrasing_family() -> None:
    phrasings: dict[str, set[str]] = {}
    for seed in range(120):
        for category in CATEGORIES:
            inst = make_instance(seed, category)
            first = inst.task.atoms[0]
            text = inst.task.instruction.replace(first.target, "X")
            if first.receptacle:
                text = text.replace(first.receptacle, "R")
            phrasings.setdefault(inst.task.subtype, set()).add(hashlib.md5(text.encode()).hexdigest()[:6])
    assert all(len(v) >= 3 for k, v in phrasings.items() if k not in ("stove",)), phrasings
