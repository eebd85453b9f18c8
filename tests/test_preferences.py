"""Preference pairs from rollouts (svll.preferences), on the built-in simulator."""

from __future__ import annotations

import json
import random
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import pytest
from pydantic import ValidationError

from svll.data.records import read_pairs
from svll.envs.sim import SimEnv, sim_task
from svll.eval.policies.base import PolicyInput
from svll.eval.violations import classify_violation
from svll.preferences import PrefsConfig, build_preferences, counterfactual_action
from svll.sim.generate import category_for_seed
from svll.sim.splits import split_seeds

REPO = Path(__file__).resolve().parents[1]



def _opts(*, progress: bool = False, **kw: object) -> PrefsConfig:
    """A PrefsConfig with counterfactual fill off unless asked (what these tests check: the rollouts' own pairs);
    ``progress`` is build_preferences' own argument, and these tests never show bars."""
    return PrefsConfig(**{"counterfactual": False, **kw})

def _tasks(n: int, start: int = 0):
    return [sim_task(s, category_for_seed(s), perturb_rate=0.0) for s in split_seeds("train", start, n)]


def _env() -> SimEnv:
    return SimEnv(image_size=64)


class Scripted:
    """Acts as the expert, except that at step ``k`` of every episode it commits the first violation
    type (in VIOLATION order) that the state allows, and records what it did."""

    uses_oracle = True
    name = "scripted"

    def __init__(self, k: int) -> None:
        self.k = k
        self.committed: list[tuple[str, int, str, str, str]] = []  # (episode, step, type, expert, action)

    def act(self, inputs: Sequence[PolicyInput]) -> list[str]:
        out = []
        for inp in inputs:
            assert inp.oracle is not None
            action = inp.oracle.expert_action
            if inp.step == self.k:
                for kind in ("failure_to_terminate", "erroneous_navigation", "invalid_navigation", "repetitive_search"):
                    bad = counterfactual_action(inp.oracle, kind, inp.known_objects, random.Random(0), inp.history)
                    if bad is not None:
                        self.committed.append((inp.episode_id, inp.step, kind, inp.oracle.expert_action, bad))
                        action = bad
                        break
            out.append(action)
        return out


def _key(p):
    return (p.prompt.episode_id, p.prompt.step, p.violation, p.chosen, p.rejected)


@pytest.mark.parametrize("k", [0, 1, 2])
def test_a_scripted_policy_yields_exactly_its_violations(tmp_path: Path, k: int) -> None:
    policy = Scripted(k)
    result = build_preferences(policy, _env, _tasks(24), tmp_path, _opts(target_pairs=1000, progress=False))
    assert policy.committed, "the script committed nothing: the test would be vacuous"
    assert sorted(_key(p) for p in result.pairs) == sorted(policy.committed)
    assert all(p.source == "rollout" and p.chosen != p.rejected for p in result.pairs)
    assert result.summary["policy_violations"] == {
        t: sum(c[2] == t for c in policy.committed) for t in result.summary["policy_violations"]
    }
    # The prompt is the step as the policy saw it: the images on disk, the history so far.
    for p in result.pairs:
        assert len(p.prompt.history) == p.prompt.step and all(Path(i).is_file() for i in p.prompt.images)
    assert [_key(p) for p in read_pairs(tmp_path / "pairs.jsonl")] == [_key(p) for p in result.pairs]


class Always(Scripted):
    """Violates at every step where some violation is possible (one episode at a time)."""

    def act(self, inputs):
        self.k = inputs[0].step
        return super().act(inputs)


def test_continue_with_expert_keeps_the_episode_on_the_expert_path(tmp_path: Path) -> None:
    policy = Always(0)
    opts = _opts(target_pairs=1000, continue_with="expert", batch_size=1, progress=False)
    result = build_preferences(policy, _env, _tasks(4), tmp_path, opts)
    assert result.pairs
    # On the expert path, the history is the expert's: never a rejected action.
    rejected = {(p.prompt.episode_id, p.prompt.step): p.rejected for p in result.pairs}
    for p in result.pairs:
        for j, past in enumerate(p.prompt.history):
            assert rejected.get((p.prompt.episode_id, j)) != past


def test_dedup_and_caps(tmp_path: Path) -> None:
    tasks = _tasks(12)
    policy = Scripted(1)
    result = build_preferences(policy, _env, tasks + tasks, tmp_path / "dup", _opts(target_pairs=1000,
                                                                                         progress=False))
    assert len({_key(p) for p in result.pairs}) == len(result.pairs) == len(policy.committed) // 2
    assert result.summary["dropped"]["duplicate"] == len(policy.committed) // 2
    capped = build_preferences(Scripted(1), _env, tasks, tmp_path / "cap",
                               _opts(target_pairs=1000, max_per_type=1, progress=False))
    counts = {t: v["rollout"] for t, v in capped.summary["by_type"].items()}
    assert max(counts.values()) == 1 and sum(counts.values()) == len(capped.pairs)
    target = build_preferences(Always(0), _env, tasks, tmp_path / "target",
                               _opts(target_pairs=2, max_per_type=100, batch_size=1, progress=False,
                                            chunk_episodes=4))
    assert len(target.pairs) == 2 and target.summary["episodes"] < len(tasks)


def test_counterfactual_pairs_fill_missing_types_and_are_marked(tmp_path: Path) -> None:
    class Expert(Scripted):
        def act(self, inputs):
            return [i.oracle.expert_action for i in inputs]

    result = build_preferences(Expert(0), _env, _tasks(8), tmp_path,
                               _opts(target_pairs=16, counterfactual=True, progress=False))
    assert result.pairs and all(p.source == "counterfactual" for p in result.pairs)
    assert result.summary["policy_violation_rate"] == 0.0
    by_type = result.summary["by_type"]
    assert all(v["rollout"] == 0 for v in by_type.values())
    assert sum(v["counterfactual"] for v in by_type.values()) == len(result.pairs)
    for p in result.pairs:
        assert p.chosen != p.rejected


def test_counterfactual_action_commits_the_asked_violation() -> None:
    env = _env()
    seen = set()
    for task in _tasks(12):
        env.reset(task)
        history: list[str] = []
        for _ in range(40):
            oracle = env.oracle()
            for kind in ("failure_to_terminate", "erroneous_navigation", "invalid_navigation", "repetitive_search"):
                bad = counterfactual_action(oracle, kind, env.known_objects, random.Random(1), history)
                if bad is not None:
                    assert classify_violation(oracle, bad) == kind and bad != oracle.expert_action
                    seen.add(kind)
            action = oracle.expert_action
            _, info = env.step(action)
            history.append(action)
            if info.done:
                break
    assert seen == {"failure_to_terminate", "erroneous_navigation", "invalid_navigation", "repetitive_search"}


def test_same_seed_same_pairs(tmp_path: Path) -> None:
    from svll.eval.policies.simple import RandomPolicy

    def run(out: Path) -> bytes:
        build_preferences(RandomPolicy(seed=3), _env, _tasks(10), out,
                          _opts(target_pairs=20, counterfactual=True, seed=3, progress=False))
        return (out / "pairs.jsonl").read_bytes()

    assert run(tmp_path / "a") == run(tmp_path / "b")


def test_include_invalid_needs_policy_continuation() -> None:
    with pytest.raises(ValidationError, match="--continue policy"):
        PrefsConfig(include_invalid=True, continue_with="expert")


def test_include_invalid_records_non_executable_actions(tmp_path: Path) -> None:
    from svll.eval.policies.simple import RandomPolicy

    result = build_preferences(RandomPolicy(seed=0), _env, _tasks(6), tmp_path,
                               _opts(target_pairs=400, include_invalid=True, max_per_type=400, progress=False))
    invalid = [p for p in result.pairs if p.violation == "invalid_action"]
    assert invalid and result.summary["by_type"]["invalid_action"]["rollout"] == len(invalid)


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=REPO)


@pytest.mark.slow
def test_prefs_build_on_a_tiny_stage2_checkpoint_then_stage3_trains(tmp_path: Path) -> None:
    base = tmp_path / "base"
    assert _run("-m", "svll.cli", "model", "tiny", "--out", str(base), "--size", "xs").returncode == 0
    s2 = tmp_path / "s2"
    out = _run("-m", "svll.train", "stage2", "--config", "configs/tiny/stage2.yaml", f"model.name_or_path={base}",
               f"output_dir={s2}", "train.max_steps=1", "data.max_samples=4", "data.eval_fraction=0", "--no-progress")
    assert out.returncode == 0, out.stderr
    prefs = tmp_path / "prefs"
    out = _run("-m", "svll.cli", "prefs", "build", "--policy", f"hf:{s2}", "--episodes", "6", "--seed", "0",
               "--temperature", "1.0", "--target-pairs", "12", "--counterfactual", "--out", str(prefs),
               "--no-progress")
    assert out.returncode == 0, out.stderr
    summary = json.loads((prefs / "summary.json").read_text())
    assert summary["pairs"] == len(read_pairs(prefs / "pairs.jsonl")) > 0
    rollout = [p for p in read_pairs(prefs / "pairs.jsonl") if p.source == "rollout"]
    assert all(p.policy_logp is not None and p.policy_logp < 0 for p in rollout)
    out = _run("-m", "svll.train", "stage3", "--config", "configs/tiny/stage3.yaml", f"model.name_or_path={s2}",
               f"output_dir={tmp_path / 's3'}", f"data.train_file={prefs / 'pairs.jsonl'}", "train.max_steps=1",
               "train.batch_size=2", "--no-progress")
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "s3" / "adapter_model.safetensors").is_file()
    # A preference round by hand: the Stage-3 adapter's own rollouts, then that adapter trained on them.
    round2 = tmp_path / "prefs2"
    out = _run("-m", "svll.cli", "prefs", "build", "--policy", f"hf:{tmp_path / 's3'}", "--episodes", "4", "--seed", "6",
               "--target-pairs", "10", "--premature-termination", "--out", str(round2), "--no-progress")
    assert out.returncode == 0, out.stderr
    assert json.loads((round2 / "summary.json").read_text())["policy"] == f"hf:{tmp_path / 's3'}"
    out = _run("-m", "svll.train", "stage3", "--config", "configs/tiny/stage3.yaml", f"model.name_or_path={s2}",
               f"output_dir={tmp_path / 's3r2'}", f"data.train_file={round2 / 'pairs.jsonl'}", "train.max_steps=1",
               "train.batch_size=2", f"lora.init_adapter={tmp_path / 's3'}", "--no-progress")
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "s3r2" / "adapter_model.safetensors").is_file()


class RejectedFirst(Scripted):
    """Tries ``Pick(Apple)`` first (rejected: nothing is within reach at the entrance), then acts as
    :class:`Scripted` with its violation at step 2."""

    def act(self, inputs):
        out = super().act(inputs)
        return ["Pick(Apple)" if inp.step == 0 else a for inp, a in zip(inputs, out, strict=True)]


def test_rollouts_follow_the_history_setting(tmp_path: Path) -> None:
    # The rejected first action is in the prompt history of the step-2 pair under the default
    # "attempted", and not under "executed".
    def run(history: str, out: Path):
        opts = _opts(target_pairs=1000, progress=False, history_actions=history)
        return build_preferences(RejectedFirst(2), _env, _tasks(24), out, opts)

    attempted, executed = run("attempted", tmp_path / "a"), run("executed", tmp_path / "e")
    assert attempted.summary["history_actions"] == "attempted" and executed.summary["history_actions"] == "executed"
    at_2 = {h: [p.prompt.history for p in r.pairs if p.prompt.step == 2] for h, r in
            (("attempted", attempted), ("executed", executed))}
    assert at_2["attempted"] and len(at_2["attempted"]) == len(at_2["executed"])
    assert all(len(h) == 2 and h[0] == "Pick(Apple)" for h in at_2["attempted"])
    assert [h[1:] for h in at_2["attempted"]] == at_2["executed"]
    # the rejected Pick(Apple) is marked in the saved prompt, for a policy trained with prompt.mark_failed
    assert all(p.prompt.meta["history_failed"] == [0] for p in attempted.pairs if p.prompt.step == 2)
    assert not any("history_failed" in p.prompt.meta for p in executed.pairs)
    assert read_pairs(tmp_path / "a" / "pairs.jsonl") == attempted.pairs
    with pytest.raises(ValidationError, match="history_actions"):
        PrefsConfig(history_actions="all")


class EndsEarly(Scripted):
    """Acts as the expert, except that at step ``k`` it says TaskCompleted() (the goal never holds that early)."""

    def act(self, inputs):
        out = []
        for inp in inputs:
            if inp.step == self.k and not inp.oracle.goal_satisfied:
                self.committed.append((inp.episode_id, inp.step, "premature_termination", inp.oracle.expert_action,
                                       "TaskCompleted()"))
                out.append("TaskCompleted()")
            else:
                out.append(inp.oracle.expert_action)
        return out


def test_premature_termination_is_an_extension_one_key_away(tmp_path: Path) -> None:
    """The paper's four types never pair a premature TaskCompleted(); prefs.premature_termination does."""
    paper = build_preferences(EndsEarly(1), _env, _tasks(8), tmp_path / "paper", _opts(target_pairs=1000))
    assert paper.pairs == [] and "premature_termination" not in paper.summary["by_type"]
    policy = EndsEarly(1)
    ext = build_preferences(policy, _env, _tasks(8), tmp_path / "ext",
                            _opts(target_pairs=1000, premature_termination=True))
    assert policy.committed and sorted(_key(p) for p in ext.pairs) == sorted(policy.committed)
    assert ext.summary["types"][-1] == "premature_termination"
    assert ext.summary["policy_violations"]["premature_termination"] == len(policy.committed)
    assert ext.summary["policy_violation_rate"] == 0.0  # the paper's four types only
    # Counterfactually: TaskCompleted() wherever the goal does not hold; the cap is target / 5.
    cf = build_preferences(EndsEarly(99), _env, _tasks(8), tmp_path / "cf",
                           _opts(target_pairs=10, premature_termination=True, counterfactual=True))
    assert cf.summary["max_per_type"] == 2
    assert cf.summary["by_type"]["premature_termination"]["counterfactual"] == 2
    assert all(p.rejected == "TaskCompleted()" for p in cf.pairs if p.violation == "premature_termination")
