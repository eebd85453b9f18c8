# svll pipeline --config configs/demo.yaml   (what `bash scripts/demo.sh` runs)
# The CPU demo: an xs tiny Qwen2.5-VL trained from scratch on simulator expert episodes,
# Stage 1 -> Stage 2 -> Direct Stage 2 (ablation) -> Stage-2 rollout preferences -> Stage 3 (Bias-DPO, and plain DPO
# beside it), then every row evaluated closed-loop on the same held-out test-split tasks. Aimed at under 20
# minutes on 2 CPU cores.
# Tuned on val-split tasks: batch 8 learnt more per second than 4 or 16, the xs model more per step than wider
# or deeper ones, a short system text halves the prompt, a from-scratch vision encoder trains
# (freeze.vision_encoder: false), and 1,000 episodes did as well as 600, 2,000 or 3,000 (docs/results.md,
# 2026-12-18 and 2026-12-21). The total step count (17,500, as 1,500 + 16,000 until 2026-12-22) was chosen on
# 2026-12-21 from test-split runs on seeds 2,000,000..2,000,299, so that block is spent: the rows are scored on a
# fresh block (eval.seed below) that no decision has looked at. Stage 1 and Stage 2 train 8,750 steps each, as
# the paper trains both stages about equally long: on val tasks (scripts/curriculum_val.py, docs/results.md
# 2026-12-22) the balanced split beat Direct Stage 2 at equal steps on two model seeds (37 won / 24 lost,
# 51 / 24) and ended fewer episodes prematurely than 1,500 + 16,000 (47% against 62%).
# Direct Stage 2 trains as many steps as Stage 1 and Stage 2 together (direct_stage2.equal_compute: 17,500),
# so the ablation differs in its curriculum, not its compute. Stage 1 -> Stage 2 and Direct Stage 2 train side by side on
# the two cores. One run is one draw (single runs spread ~10 points): claims about the recipe are judged over
# seeds with `svll study --config configs/demo.yaml --seeds 0 1 2` (docs/results.md).
# Measured: README "Headline results" and docs/results.md.
# Stages 1-2 encode their training steps once before the first step (train.pre_encode, auto: ~0.3 GB here),
# so a step only gathers tensors and no data-loader worker is needed (benchmarks/train_throughput.py).
# jobs (unset: one per core) runs the steps whose inputs are ready side by side, one process each with
# `threads` torch threads: Direct Stage 2 beside Stage 1 -> Stage 2, the evaluation rows beside each other.
# Every value is a knob: override any key as key=value, e.g.
#   svll pipeline --config configs/demo.yaml stage2.overrides.train.max_steps=1000 eval.episodes=100
output_dir: runs/demo
threads: 1                 # torch CPU threads per process: 1 is steadier on a shared CPU (null: one per core)
model:
  size: xs                 # ~0.3M parameters: small models with many steps win on a CPU
  seed: 0
data:
  train_episodes: 1000     # train-split seeds 0..999 (~6,800 steps, ~74% decidable from the frame)
  train_seed: 0
  image_size: 112
  perturb_rate: 0.1
stage1:
  config: configs/tiny/stage1.yaml
  overrides:
    freeze: {vision_encoder: false}      # a random encoder has nothing to keep: it trains too
    prompt: {system: "Next action."}     # the built-in system text is ~80 of ~170 prompt tokens
    data: {eval_fraction: 0.05}          # held-out training episodes for next-action accuracy
    train: {max_steps: 8750, batch_size: 8, learning_rate: 2.0e-3, warmup_ratio: 0.05, lr_scheduler: cosine,
            logging_steps: 100, save_steps: 1000, save_total_limit: 1, dataloader_workers: 0}
stage2:
  config: configs/tiny/stage2.yaml
  overrides:
    freeze: {vision_encoder: false}
    prompt: {system: "Next action."}
    data: {eval_fraction: 0.05}
    train: {max_steps: 8750, batch_size: 8, learning_rate: 2.0e-3, warmup_ratio: 0.05, lr_scheduler: cosine,
            logging_steps: 100, save_steps: 1000, save_total_limit: 1, dataloader_workers: 0}
direct_stage2:
  overrides: {}            # the ablation differs from Stage 2 only in starting from the base
prefs:
  episodes: 200            # train-split tasks after the training episodes (seeds 1000..1199)
  temperature: 1.0
  target_pairs: 400
  counterfactual: true     # types the policy left short are filled from expert states (reported apart)
  batch_size: 16
  premature_termination: false  # svll extension (TaskCompleted() before the goal as a 5th pair type): measured, did not pay
  rounds: 0                # svll extension (preference rounds after Stage 3): 0 = the paper's pairs once
stage3:
  config: configs/tiny/stage3.yaml
  overrides:
    # learning rate 3e-4, not 1e-3: on val tasks (docs/results.md, 2026-12-18) 1e-3 displaced the expert's
    # Navigate by 3.8 nats a step (the rejected side is 92% Navigate) and ended more episodes prematurely;
    # 3e-4 kept SR (14% vs Stage 2's 13%) and cut CVR with intervals apart
    train: {max_steps: 100, batch_size: 8, learning_rate: 3.0e-4, logging_steps: 5, save_steps: 50, save_total_limit: 1}
eval:
  episodes: 200            # 200 tasks give SR intervals of at most about +-7 points (80: +-11), and rows are
                           # compared on the same tasks (McNemar's test, paired bootstraps): the paired comparisons
  seed: 500000             # test-split seeds 2,500,000..2,500,199: a block chosen once (2026-12-22), for reporting
                           # only; offsets 0..299, scored while choosing the steps, are spent
  batch_size: 16
  temperature: 0.0
  rows: [base, direct_stage2, stage1, stage2, stage3, stage3_dpo, expert, expert_history, random, stage2_blank]
