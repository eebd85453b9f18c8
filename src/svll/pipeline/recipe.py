"""The SVLL recipe end to end, resumable: ``svll pipeline --config configs/demo.yaml [--from STEP] [key=value ...]``.

Steps, in order, all writing into one run directory (``output_dir``)::

    data         simulator expert episodes, train split          -> data/train/ (train.json, images, tasks.jsonl)
    eval_tasks   the held-out task list, test split, tasks only  -> data/test/tasks.jsonl
    base         the tiny random Qwen2.5-VL (or model.name_or_path) -> base/
    stage1       SFT, spatial subset, history blocked (from base)  -> stage1/
    stage2       SFT, every step, history full (from stage1)       -> stage2/
    direct_stage2  Stage 2 from the base: the paper's ablation      -> direct_stage2/
    prefs        Stage-2 rollouts (temperature sampling, train split) -> prefs/ (pairs.jsonl, summary.json)
    stage3       LoRA + Bias-DPO on those pairs (from stage2)      -> stage3/
    prefs_round<k>, stage3_round<k>, eval_stage3_round<k>  (k = 2 .. prefs.rounds + 1, svll extension)
                 the previous Stage-3 policy's rollouts, its adapter trained further on them
                 (reference: stage2, adapter off), evaluated  -> prefs_round<k>/, stage3_round<k>/
    eval_<row>   closed-loop evaluation on data/test/tasks.jsonl   -> eval/<row>.json
    report       findings, paired comparisons, Table 1, chart, categories, violations, loss curves,
                 preference summary                            -> report.md, comparisons.json

Each step names the steps it reads (its ``deps``: a DAG). With ``jobs`` above 1 (default: one per CPU
core) the steps whose inputs are ready run side by side, each in a worker process with ``threads`` torch
threads (:mod:`svll.pipeline.jobs`): Direct Stage 2 beside Stage 1 -> Stage 2, the reference rows
beside the training, the evaluation rows beside each other; ``jobs: 1`` runs them one after the other
in this process, in the order above. The results are the same.

Each finished step writes ``steps/<step>.done.json``: its fingerprint — a hash of the step's resolved
config and of the run ids of the steps it reads — its run id, timing and a summary. A rerun skips a
step whose marker's fingerprint matches (and whose outputs exist); a step whose config changed is
redone from an empty output directory, and since its new run gets a new run id, everything that read
its output is redone too. ``--from STEP`` drops the markers of STEP and every later step. A step that
died before its marker (``steps/<step>.started.json`` only) is redone; a training stage whose
started marker has the same fingerprint and which left a checkpoint resumes from it
(``train.resume``).

Rows (``eval.rows``) and their labels are the paper's: Base (zero-shot), Direct Stage 2, SVLL-Stage 1,
SVLL-Stage 2, SVLL-Stage 3, plus the Expert and Random reference policies, the reference "Expert,
frame + history only" (the expert with exactly a trained policy's inputs: the current frames and the
action list, no earlier frame, no word of which actions were rejected; how much of the held-out set
such a policy can solve without remembering frames) and the
control "SVLL-Stage 2, images blanked" (the Stage-2 policy fed a black frame of the same size). Every row
runs on the same held-out tasks (test-split seeds, never trained on). A stage that no chosen row
needs is not trained (Direct Stage 2 without its row; preferences and Stage 3 without the Stage-3 row).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import yaml

from svll.atomic import atomic_write_json, atomic_write_text
from svll.config.eval import EvalConfig, EvalLoopConfig
from svll.config.overrides import expand_dotted, has_dotted, merge, read_yaml, set_dotted, validate
from svll.config.pipeline import (
    ROWS,
    STEPS,
    PipelineConfig,
    Row,
    read_pipeline_config,
    round_numbers,
    round_row,
)
from svll.config.prefs import PrefsConfig
from svll.config.stages import STAGE_CONFIGS, StageConfig
from svll.errors import ConfigError, SvllError
from svll.locks import lock_directory
from svll.losses import STANDARD_DPO
from svll.pipeline.jobs import ParallelStepRunner
from svll.pipeline.report import COMPARISONS_FILENAME
from svll.pipeline.steps import PipelineResult, PipelineStep, RunLayout, WorkerSpec
from svll.sim.views import OBSERVE_ORDER

__all__ = [
    "ROWS",
    "STEPS",
    "PipelineConfig",
    "PipelineResult",
    "load_pipeline_config",
    "pipeline_jobs",
    "pipeline_worker",
    "resolve_stage_configs",
    "run_pipeline",
]

CONFIG_FILENAME = "pipeline_config.yaml"
_STEP_LABELS = {"stage2": "Stage-2", "stage3": "Stage-3"}


PLAIN_DPO: dict[str, float] = {f"bdpo.{k}": v for k, v in STANDARD_DPO.items()}
"""The plain-DPO Stage 3 (``stage3_dpo``): Stage 3's config with the loss at standard DPO."""

# Keys of a stage config the pipeline sets itself: overriding them would break the chain.
_PIPELINE_KEYS = ("stage", "output_dir", "model.name_or_path", "data.train_file", "train.resume")


def load_pipeline_config(path: str | os.PathLike[str], overrides: Sequence[str] | None = None) -> PipelineConfig:
    """Read a pipeline YAML, apply dotted ``key=value`` overrides and validate (stage configs included).

    ``stage2.overrides.train.learning_rate=5e-4`` reaches into a stage's overrides like any other key.

    Raises:
        ConfigError: naming the file and the key of every problem.
    """
    cfg = read_pipeline_config(path, overrides)
    resolve_stage_configs(cfg, source=str(path))  # every stage's errors now, not after an hour of training
    return cfg


def _stage_config(
    stage: str, config_path: str, layers: Sequence[tuple[str, dict[str, Any]]], fixed: dict[str, Any], source: str
) -> StageConfig:
    """A stage YAML with the pipeline's override layers merged in and the chaining keys set, validated."""
    data = read_yaml(config_path)
    file_stage = data.get("stage")
    if file_stage is not None and file_stage != stage:
        raise ConfigError(f"{source}: {config_path!r} is a {file_stage!r} config, not {stage!r}")
    names = []
    for where, overrides in layers:
        expanded = expand_dotted(overrides, where)
        for key in _PIPELINE_KEYS:
            if has_dotted(expanded, key):
                raise ConfigError(f"{source}: key '{where}.{key}': set by the pipeline, cannot be overridden")
        data = merge(data, expanded)
        names.append(where)
    data["stage"] = stage
    for key, value in fixed.items():
        set_dotted(data, key.split("."), value, what=f"{source}: {config_path}: key {key!r}")
    return validate(STAGE_CONFIGS[stage], data, f"{source}: {config_path} + {' + '.join(names)}")  # type: ignore[return-value]


def _base_path(cfg: PipelineConfig, layout: RunLayout) -> str:
    return cfg.model.name_or_path or str(layout.stage("base"))


def resolve_stage_configs(cfg: PipelineConfig, *, source: str = "pipeline") -> dict[str, StageConfig]:
    """The resolved stage configs of the pipeline: ``stage1``, ``stage2``, ``direct_stage2``, ``stage3``."""
    layout = RunLayout(Path(cfg.output_dir))
    train_file = str(layout.train_data / "train.json")
    base = _base_path(cfg, layout)
    s2_layers = [("stage2.overrides", cfg.stage2.overrides)]
    stage1 = _stage_config("stage1", cfg.stage1.config, [("stage1.overrides", cfg.stage1.overrides)], {
        "output_dir": str(layout.stage("stage1")), "model.name_or_path": base, "data.train_file": train_file,
    }, source)
    stage2 = _stage_config("stage2", cfg.stage2.config, s2_layers, {
        "output_dir": str(layout.stage("stage2")), "model.name_or_path": str(layout.stage("stage1")),
        "data.train_file": train_file,
    }, source)
    direct_layers = []
    if cfg.direct_stage2.equal_compute:
        if stage1.train.max_steps <= 0 or stage2.train.max_steps <= 0:
            raise ConfigError(f"{source}: key 'direct_stage2.equal_compute': needs train.max_steps set (> 0) in stage1 "
                              f"and stage2, got {stage1.train.max_steps} and {stage2.train.max_steps} (epochs give "
                              "different step counts on the spatial subset and the temporal set); set both, or "
                              "direct_stage2.equal_compute: false")
        steps = stage1.train.max_steps + stage2.train.max_steps
        direct_layers = [("direct_stage2.equal_compute", {"train": {"max_steps": steps}})]
    return {
        "stage1": stage1,
        "stage2": stage2,
        "direct_stage2": _stage_config(
            "stage2", cfg.stage2.config, [*s2_layers, *direct_layers, ("direct_stage2.overrides", cfg.direct_stage2.overrides)], {
                "output_dir": str(layout.stage("direct_stage2")), "model.name_or_path": base, "data.train_file": train_file,
            }, source),
        **{name: _stage_config("stage3", cfg.stage3.config, [("stage3.overrides", cfg.stage3.overrides)], {
            "output_dir": str(layout.stage(name)), "model.name_or_path": str(layout.stage("stage2")),
            "data.train_file": str(layout.prefs / "pairs.jsonl"), **loss,
        }, source) for name, loss in (("stage3", {}), ("stage3_dpo", PLAIN_DPO))},
        **{f"stage3_round{k}": _stage_config("stage3", cfg.stage3.config, [("stage3.overrides", cfg.stage3.overrides)], {
            "output_dir": str(layout.stage(f"stage3_round{k}")), "model.name_or_path": str(layout.stage("stage2")),
            "data.train_file": str(round_prefs_dir(layout, k) / "pairs.jsonl"),
            "lora.init_adapter": str(layout.stage(previous_stage3(k))),
        }, source) for k in round_numbers(cfg.prefs.rounds)},
    }


def previous_stage3(k: int) -> str:
    """The step whose adapter preference round ``k`` starts from (and rolls out): ``stage3`` for round 2."""
    return "stage3" if k == 2 else f"stage3_round{k - 1}"


def round_prefs_dir(layout: RunLayout, k: int) -> Path:
    """Where preference round ``k``'s pairs go."""
    return layout.root / f"prefs_round{k}"


def row_spec(key: str) -> Row:
    """The row ``key``: one of :data:`ROWS`, or ``stage3_round<k>`` (a preference round's)."""
    if key in ROWS:
        return ROWS[key]
    if key.startswith("stage3_round") and key[len("stage3_round"):].isdigit():
        return round_row(int(key[len("stage3_round"):]))
    raise SvllError(f"unknown evaluation row {key!r}")


class Pipeline(ParallelStepRunner):
    """Builds the SVLL step list from a config and runs it, skipping what is already done."""

    def __init__(self, cfg: PipelineConfig, *, progress: bool = True, echo: Callable[[str], None] = print,
                 command: str | None = None) -> None:
        super().__init__(RunLayout(Path(cfg.output_dir)), [], echo, jobs=pipeline_jobs(cfg), threads=cfg.threads)
        self.cfg = cfg
        self.progress = progress
        self.command = command
        self.stages = resolve_stage_configs(cfg)
        self.rounds = round_numbers(cfg.prefs.rounds) if "stage3" in cfg.eval.rows else []
        self.rows = [k for k in ROWS if k in cfg.eval.rows]
        if self.rounds:
            at = self.rows.index("stage3") + 1
            self.rows[at:at] = [f"stage3_round{k}" for k in self.rounds]
        self.steps = self._build_steps()

    # -- step list ------------------------------------------------------------------------------

    def _needed(self) -> set[str]:
        rows = set(self.rows)
        need = {"data", "eval_tasks", "base", "stage1", "stage2", "report"} | {f"eval_{r}" for r in rows}
        if "direct_stage2" in rows:
            need.add("direct_stage2")
        if "stage3" in rows:
            need |= {"prefs", "stage3"}
            need |= {f"{step}_round{k}" for k in self.rounds for step in ("prefs", "stage3")}
        if "stage3_dpo" in rows:
            need |= {"prefs", "stage3_dpo"}
        if self.likelihood_models():
            need.add("likelihood")
        return need

    def likelihood_models(self) -> list[str]:
        """The steps whose expert log-likelihood the ``likelihood`` step scores: Stage 2 and each Stage 3 row
        (none when ``eval.likelihood_episodes`` is 0 or no Stage 3 row is chosen)."""
        stage3 = [k for k in ("stage3", "stage3_dpo") if k in self.rows]
        return ["stage2", *stage3] if stage3 and self.cfg.eval.likelihood_episodes else []

    def _build_steps(self) -> list[PipelineStep]:
        cfg, lay = self.cfg, self.layout
        d = cfg.data
        size = list(d.image_size) if isinstance(d.image_size, tuple) else d.image_size
        # observe_order: Observe()'s frames became left, right, back (Embodied-Reasoner's training order); data,
        # rollouts and evaluations rendered in the older order (left, back, right) are redone, not mixed.
        gen = {"image_size": size, "perturb_rate": d.perturb_rate, "categories": list(d.categories), "labels": d.labels,
               "observe_order": OBSERVE_ORDER}
        stage_cfg = {name: _stage_fingerprint_config(c) for name, c in self.stages.items()}
        prefs_cfg = cfg.prefs.model_dump(mode="json", exclude={"rounds"})  # rounds add steps; they change no pair
        prefs_seed = cfg.prefs.seed if cfg.prefs.seed is not None else (
            d.train_seed + d.train_episodes if cfg.prefs.split == "train" else 0)
        all_steps = [
            PipelineStep("data", (), {"episodes": d.train_episodes, "seed": d.train_seed, "split": "train", **gen,
                              **({"mistake_rate": d.mistake_rate, "mistake_history": mistake_history(cfg)}
                                 if d.mistake_rate else {})},
                 self._run_data, (lay.train_data,), (lay.train_data / "train.json",)),
            PipelineStep("eval_tasks", (), {"episodes": cfg.eval.episodes, "seed": cfg.eval.seed, "split": "test", **gen},
                 self._run_eval_tasks, (lay.test_tasks.parent,), (lay.test_tasks,)),
            PipelineStep("base", (), {"size": cfg.model.size, "seed": cfg.model.seed} if not cfg.model.name_or_path
                 else {"name_or_path": cfg.model.name_or_path},
                 self._run_base, () if cfg.model.name_or_path else (lay.stage("base"),),
                 () if cfg.model.name_or_path else (lay.stage("base") / "config.json",)),
            *(PipelineStep(name, deps, stage_cfg[name], self._stage_runner(name), (lay.stage(name),),
                   (lay.stage(name) / "train_report.json",), resumable=True)
              for name, deps in (("stage1", ("data", "base")), ("stage2", ("data", "stage1")),
                                 ("direct_stage2", ("data", "base")))),
            PipelineStep("prefs", ("stage2",), {**prefs_cfg, "seed": prefs_seed, **gen,
                                        "device": cfg.eval.device, "history_actions": prefs_history(cfg)},
                 lambda resume: self._run_prefs(prefs_seed), (lay.prefs,), (lay.prefs / "pairs.jsonl",)),
            *(PipelineStep(name, ("stage2", "prefs"), stage_cfg[name], self._stage_runner(name), (lay.stage(name),),
                           (lay.stage(name) / "train_report.json",), resumable=True) for name in ("stage3", "stage3_dpo")),
            PipelineStep("likelihood", tuple(self.likelihood_models()),
                         {"episodes": cfg.eval.likelihood_episodes, "seed": LIKELIHOOD_SEED,
                          "split": "val", **gen, "device": cfg.eval.device},
                         self._run_likelihood, (lay.likelihood_data, lay.likelihood), (lay.likelihood,)),
        ]
        for k in round_numbers(cfg.prefs.rounds):
            # Round k: the previous adapter's rollouts on the next `episodes` fresh seeds, then that adapter trained on.
            seed_k, prev, out_k = prefs_seed + (k - 1) * cfg.prefs.episodes, previous_stage3(k), round_prefs_dir(lay, k)
            name = f"stage3_round{k}"
            all_steps += [
                PipelineStep(f"prefs_round{k}", (prev,), {**prefs_cfg, "seed": seed_k, **gen, "device": cfg.eval.device,
                                                          "history_actions": prefs_history(cfg), "policy": prev},
                             self._prefs_runner(seed_k, prev, out_k), (out_k,), (out_k / "pairs.jsonl",)),
                PipelineStep(name, ("stage2", f"prefs_round{k}", prev), stage_cfg[name], self._stage_runner(name),
                             (lay.stage(name),), (lay.stage(name) / "train_report.json",), resumable=True),
            ]
        # Every row runs under the eval section's loop settings (a key added to EvalLoopConfig later needs
        # its old behaviour in LATER_DEFAULTS, or every finished row is redone).
        eval_common = cfg.eval.model_dump(mode="json", include=set(EvalLoopConfig.model_fields))
        for key in self.rows:
            row = row_spec(key)
            deps = ("eval_tasks",) + ((row.model,) if row.model else ())
            all_steps.append(PipelineStep(f"eval_{key}", deps, {"row": key, "label": row.label, "spec": self._spec(row),
                                                        "blank_images": row.blank_images, **eval_common},
                                  self._eval_runner(key), (lay.eval(key),), (lay.eval(key),)))
        needed = self._needed()
        steps = [s for s in all_steps if s.name in needed]
        report_deps = tuple(s.name for s in steps)
        steps.append(PipelineStep("report", report_deps, {"rows": self.rows}, self._run_report,
                          (lay.root / "report.md", lay.root / "report.png", lay.root / "loss_curves.png",
                           lay.root / COMPARISONS_FILENAME),
                          (lay.root / "report.md",)))
        return steps

    def _spec(self, row: Row) -> str:
        if row.model is None:
            return str(row.spec)
        path = _base_path(self.cfg, self.layout) if row.model == "base" else str(self.layout.stage(row.model))
        return f"hf:{path}"

    # -- running ----------------------------------------------------------------------------------

    def worker_spec(self) -> WorkerSpec:
        """A worker rebuilds this pipeline from its config (:func:`pipeline_worker`)."""
        payload = {"config": self.cfg.model_dump(mode="json"), "progress": self.progress, "command": self.command}
        return WorkerSpec("svll.pipeline.recipe:pipeline_worker", payload, self.worker_threads())

    def run(self, from_step: str | None = None) -> PipelineResult:
        """Run every step not already done with the same fingerprint; ``from_step`` forces a restart there."""
        names = [s.name for s in self.steps]
        if from_step is not None:
            if from_step == "eval":
                from_step = next((n for n in names if n in {f"eval_{k}" for k in ROWS}), "report")
            if from_step not in STEPS and from_step not in names:
                raise SvllError(f"--from: unknown step {from_step!r}; steps: {', '.join(STEPS)} (or eval)")
            if from_step not in names:
                raise SvllError(f"--from: step {from_step!r} is not part of this pipeline (eval.rows leaves it out)")
        root = self.layout.root
        root.mkdir(parents=True, exist_ok=True)
        atomic_write_text(root / CONFIG_FILENAME, yaml.safe_dump(self.cfg.model_dump(mode="json"), sort_keys=False))
        return self.run_steps(from_step)

    # -- the steps' work ------------------------------------------------------------------------

    def _run_data(self, resume: bool) -> dict[str, Any]:
        from svll.sim.generate import generate_dataset

        d = self.cfg.data
        r = generate_dataset(self.layout.train_data, episodes=d.train_episodes, seed=d.train_seed, split="train",
                             image_size=d.image_size, labels=d.labels, categories=d.categories,
                             perturb_rate=d.perturb_rate, mistake_rate=d.mistake_rate,
                             mistake_history=mistake_history(self.cfg), progress=self.progress)
        return {"episodes": r.n_episodes, "steps": r.n_steps, "decidable": r.n_decidable, "images": r.n_images,
                "seeds": list(r.seeds), "split": r.split,
                "mistakes": r.n_mistakes,
                "line": f"{r.n_episodes} train-split episodes (seeds {r.seeds[0]}..{r.seeds[1]}), {r.n_steps} steps, "
                        f"{r.n_decidable / max(1, r.n_steps - r.n_mistakes):.0%} decidable from the frame"
                        + (f", {r.n_mistakes} of them deliberate mistakes (recovery demonstrations)" if r.n_mistakes else "")}

    def _run_eval_tasks(self, resume: bool) -> dict[str, Any]:
        from svll.sim.generate import generate_dataset

        d, e = self.cfg.data, self.cfg.eval
        r = generate_dataset(self.layout.test_tasks.parent, episodes=e.episodes, seed=e.seed, split="test",
                             image_size=d.image_size, labels=d.labels, categories=d.categories,
                             perturb_rate=d.perturb_rate, tasks_only=True, progress=self.progress)
        return {"episodes": r.n_episodes, "seeds": list(r.seeds), "split": r.split,
                "line": f"{r.n_episodes} held-out test-split tasks (seeds {r.seeds[0]}..{r.seeds[1]})"}

    def _run_base(self, resume: bool) -> dict[str, Any]:
        if self.cfg.model.name_or_path:
            return {"name_or_path": self.cfg.model.name_or_path, "line": f"using {self.cfg.model.name_or_path}"}
        from svll.modeling import save_tiny_model
        from svll.modeling.freeze import count_parameters
        from svll.modeling.loading import load_model_and_processor

        m = self.cfg.model
        out = save_tiny_model(self.layout.stage("base"), size=m.size, seed=m.seed)
        model, _ = load_model_and_processor(out)
        n = count_parameters(model).trainable
        return {"size": m.size, "seed": m.seed, "parameters": n,
                "line": f"tiny Qwen2.5-VL {m.size} (seed {m.seed}), {n:,} parameters"}

    def _stage_runner(self, name: str) -> Callable[[bool], dict[str, Any]]:
        def run(resume: bool) -> dict[str, Any]:
            from svll.trainers.stages import run_stage

            cfg = self.stages[name].model_copy(deep=True)
            cfg.train.resume = resume
            return _stage_summary(run_stage(cfg, progress=self.progress).report)

        return run

    def _prefs_runner(self, seed: int, policy_step: str, out: Path) -> Callable[[bool], dict[str, Any]]:
        def run(resume: bool) -> dict[str, Any]:
            return self._run_prefs(seed, policy_step, out)

        return run

    def _run_prefs(self, seed: int, policy_step: str = "stage2", out: Path | None = None) -> dict[str, Any]:
        from svll.eval.environments import EnvOptions, build_env
        from svll.eval.policies import PolicyOptions, build_policy
        from svll.preferences import build_preferences

        p, d = self.cfg.prefs, self.cfg.data
        setup = build_env("sim", EnvOptions(episodes=p.episodes, seed=seed, categories=list(d.categories),
                                            image_size=d.image_size,
                                            extra={"split": p.split, "perturb_rate": d.perturb_rate, "labels": d.labels}))
        policy = build_policy(f"hf:{self.layout.stage(policy_step)}",
                              PolicyOptions(seed=seed, temperature=p.temperature, device=self.cfg.eval.device))
        config = PrefsConfig(**p.model_dump(exclude={"rounds"})).model_copy(
            update={"seed": seed, "history_actions": prefs_history(self.cfg)})
        result = build_preferences(policy, setup.factory, setup.tasks, out or self.layout.prefs, config,
                                   progress=self.progress)
        s = result.summary
        rollout = sum(v["rollout"] for v in s["by_type"].values())
        who = _STEP_LABELS.get(policy_step, policy_step)
        return {"pairs": s["pairs"], "rollout": rollout, "counterfactual": s["pairs"] - rollout,
                "policy": policy_step, "policy_violation_rate": s["policy_violation_rate"],
                "line": f"{s['pairs']} pairs ({rollout} from {s['episodes']} rollouts, {s['pairs'] - rollout} "
                        f"counterfactual); {who} violation rate {100 * s['policy_violation_rate']:.1f}% "
                        f"of {s['policy_actions']} sampled actions"}

    def _run_likelihood(self, resume: bool) -> dict[str, Any]:
        from svll.data.sources import load_steps
        from svll.eval.offline import action_logps
        from svll.eval.policies import PolicyOptions, build_policy
        from svll.sim.generate import generate_dataset

        d, lay = self.cfg.data, self.layout
        r = generate_dataset(lay.likelihood_data, episodes=self.cfg.eval.likelihood_episodes, seed=LIKELIHOOD_SEED,
                             split="val", image_size=d.image_size, labels=d.labels, categories=d.categories,
                             perturb_rate=d.perturb_rate, progress=self.progress)
        steps = load_steps(lay.likelihood_data / "train.json").steps
        logps = {}
        for name in self.likelihood_models():
            policy = build_policy(f"hf:{lay.stage(name)}", PolicyOptions(device=self.cfg.eval.device))
            logps[name] = action_logps(policy.model, policy.encoder, steps)
        doc = likelihood_summary(logps, episodes=r.n_episodes, seeds=list(r.seeds))
        atomic_write_json(lay.likelihood, doc)
        parts = [f"{name} {doc['models'][name]['delta']:+.3f} nats/step" for name in logps if name != "stage2"]
        return {"steps": len(steps), **{f"delta_{k}": v["delta"] for k, v in doc["models"].items() if k != "stage2"},
                "line": f"expert log-likelihood on {len(steps)} val expert steps, Stage 2 "
                        f"{doc['models']['stage2']['mean']:.3f}; change: {', '.join(parts)}"}

    def _eval_runner(self, key: str) -> Callable[[bool], dict[str, Any]]:
        def run(resume: bool) -> dict[str, Any]:
            return self._run_eval(key)

        return run

    def eval_config(self, key: str) -> EvalConfig:
        """The evaluation of row ``key``: the ``eval`` section's loop settings on the held-out tasks."""
        row, e = row_spec(key), self.cfg.eval
        loop = e.model_dump(include=set(EvalLoopConfig.model_fields))
        return EvalConfig(**loop, policy=self._spec(row), env="sim", label=row.label,
                          tasks=str(self.layout.test_tasks), blank_images=row.blank_images)

    def _run_eval(self, key: str) -> dict[str, Any]:
        from svll.eval.evaluate import evaluate, result_line
        from svll.eval.results import write_results

        results = evaluate(self.eval_config(key), progress=self.progress, pipeline_row=key)
        write_results(results, self.layout.eval(key))
        m = results["metrics"]
        return {"label": results["label"], **{k: m[k]["value"] for k in m}, "n": results["n_episodes"],
                "line": f"{result_line(results)} on {results['n_episodes']} held-out episodes"}

    def _run_report(self, resume: bool) -> dict[str, Any]:
        from svll.pipeline.report import write_pipeline_report

        path = write_pipeline_report(self)
        return {"report": str(path), "line": str(path)}


LIKELIHOOD_SEED = 100_000
"""First val-split seed of the ``likelihood`` step's expert episodes (apart from the val tasks tuning scores on)."""


def likelihood_summary(logps: dict[str, list[float]], *, episodes: int, seeds: list[int]) -> dict[str, Any]:
    """The expert's log-likelihood per model and its change from Stage 2 (the likelihood displacement).

    Args:
        logps: model step -> ``log pi(a_t | x_t)`` of each held-out expert step (the same steps for every model);
            ``stage2`` is the reference.
        episodes: expert episodes the steps come from.
        seeds: their first and last task seed.

    Returns:
        ``{"steps", "episodes", "seeds", "models": {name: {"mean", "delta", "lower_share", "logps"}}}``: ``mean`` in
        nats per step, ``delta`` the mean change from Stage 2, ``lower_share`` the share of steps where the model
        gives the expert's action less probability than Stage 2 does.
    """
    ref = logps["stage2"]
    n = len(ref)
    models = {}
    for name, values in logps.items():
        if len(values) != n:
            raise ValueError(f"{name}: {len(values)} log-probs, expected {n} (stage2's)")
        models[name] = {"mean": sum(values) / max(1, n), "delta": sum(v - r for v, r in zip(values, ref)) / max(1, n),
                        "lower_share": sum(v < r for v, r in zip(values, ref)) / max(1, n), "logps": values}
    return {"steps": n, "episodes": episodes, "seeds": seeds, "models": models}


def pipeline_jobs(cfg: PipelineConfig) -> int:
    """Steps side by side at most: ``jobs``, or the number of CPU cores when unset."""
    return cfg.jobs if cfg.jobs is not None else max(1, os.cpu_count() or 1)


def pipeline_worker(payload: dict[str, Any]) -> Pipeline:
    """The pipeline a worker process runs steps of (:class:`~svll.pipeline.steps.WorkerSpec`'s factory):
    the same config, so the same steps; what the steps print goes to stdout, relayed by the scheduler."""
    cfg = PipelineConfig.model_validate(payload["config"])
    return Pipeline(cfg, progress=bool(payload["progress"]), echo=lambda line: print(line, flush=True),
                    command=payload.get("command"))


def mistake_history(cfg: PipelineConfig) -> str:
    """Where the training data's rejected mistakes go: ``data.mistake_history``, else ``eval.history_actions``."""
    return cfg.data.mistake_history or cfg.eval.history_actions


def prefs_history(cfg: PipelineConfig) -> str:
    """The history setting of the preference rollouts: ``prefs.history_actions``, else ``eval.history_actions``."""
    return cfg.prefs.history_actions or cfg.eval.history_actions


def _stage_fingerprint_config(cfg: StageConfig) -> dict[str, Any]:
    dumped = cfg.model_dump(mode="json")
    dumped.get("train", {}).pop("resume", None)  # how it got there, not what it is
    return dumped


def _stage_summary(report: dict[str, Any]) -> dict[str, Any]:
    losses = [e for e in report.get("losses", []) if isinstance(e.get("loss"), (int, float))]
    out: dict[str, Any] = {"global_step": report.get("train", {}).get("global_step")}
    line = f"{out['global_step']} steps"
    if losses:
        out["loss_first"], out["loss_last"] = losses[0]["loss"], losses[-1]["loss"]
        line += f", loss {out['loss_first']:.3f} -> {out['loss_last']:.3f}"
    ev = report.get("eval")
    if ev:
        out["action_accuracy"], out["eval_n"] = ev["action_accuracy"], ev["n"]
        line += f", held-out next-action accuracy {ev['action_accuracy']:.3f} ({ev['n']} steps)"
    if "pairs" in report.get("data", {}):
        line += f", {report['data']['pairs']} pairs"
    out["line"] = line
    return out


def config_warnings(cfg: PipelineConfig) -> list[str]:
    """Settings that are valid together but probably not meant: each a sentence saying why."""
    out = []
    if cfg.data.mistake_rate and mistake_history(cfg) != cfg.eval.history_actions:
        out.append(f"data.mistake_history={mistake_history(cfg)} (where rejected mistakes go in the training "
                   f"histories) differs from eval.history_actions={cfg.eval.history_actions}: the training and "
                   "evaluation histories differ")
    marked = [name for name, c in resolve_stage_configs(cfg).items()
              if name != "stage1" and getattr(c.prompt, "mark_failed", False)]
    if marked and (not cfg.data.mistake_rate or mistake_history(cfg) == "executed"):
        out.append(f"{', '.join(marked)} prompt.mark_failed is on but no training history holds a rejected action "
                   f"(data.mistake_rate={cfg.data.mistake_rate}, data.mistake_history={mistake_history(cfg)}): the "
                   "model never sees a '(failed)' mark in training, only in evaluation")
    return out


def run_pipeline(cfg: PipelineConfig, *, from_step: str | None = None, progress: bool = True,
                 echo: Callable[[str], None] = print, command: str | None = None) -> PipelineResult:
    """Run the pipeline ``cfg`` describes, skipping steps already done with the same fingerprint.

    Args:
        cfg: a validated config (:func:`load_pipeline_config`).
        from_step: force a restart at this step (one of :data:`STEPS`, or ``eval``).
        progress: progress bars inside the steps (the per-step lines are always printed).
        echo: where the per-step lines go (also appended to ``output_dir/pipeline.log``); with ``jobs`` above
            1, what the steps print comes from their workers to stdout and stderr, a line at a time, each
            prefixed with its step (``[stage2] ...``).
        command: the command line, quoted in the report.

    Returns:
        The run directory, the report path and what happened to each step.
    """
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    for warning in config_warnings(cfg):
        echo(f"svll pipeline: warning: {warning}")
    pipeline = Pipeline(cfg, progress=progress, echo=echo, command=command)
    # The run directory is locked for the whole run: its stages (in this process or a worker) share the lock.
    with lock_directory(cfg.output_dir, what="run directory", command=command):
        return pipeline.run(from_step)
