"""What do a model's image features carry? A linear probe of which receptacles a room view shows.

The simulator's room views (the entrance frame and the three ``Observe()`` frames) each show up to 4
receptacles. For every checkpoint given, the frames go through the model's own image processor and
vision tower (encoder + merger: the tokens the language model reads), the tokens of a frame are
concatenated, and one logistic regression per receptacle type is fitted on frames of train-split
tasks and scored on frames of val-split tasks. It prints, per checkpoint, the share of (frame, type)
pairs right, the share of frames whose whole set of receptacles is right, and recall / precision of
"shown". A high score says the frames' content reaches the language model linearly readable; a
policy that still ignores it is limited by what its language model learnt, not by its encoder.

    python benchmarks/vision_probe.py CHECKPOINT [CHECKPOINT ...] [--train-tasks 600] [--val-tasks 150]

A checkpoint is a directory (svll's tiny base from ``svll model tiny``, a Stage 1/2 output) or a hub id.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")


def room_frames(split: str, count: int, image_size: int) -> tuple[list, list[tuple[str, ...]]]:
    """The entrance frame and the three ``Observe()`` frames of ``count`` search tasks of ``split``,
    with the receptacle types each frame shows."""
    from svll.actions import Action
    from svll.sim.episode import Simulation, make_instance
    from svll.sim.render import render_view
    from svll.sim.splits import split_seeds

    images, shown = [], []
    for seed in split_seeds(split, 0, count):
        sim = Simulation(make_instance(seed, "search"), 0.0)
        for act in (None, Action("Observe")):
            if act is not None:
                sim.step(act)
            for view in sim.views():
                images.append(render_view(view, image_size))
                shown.append(tuple(r.name for r in view.receptacles))
    return images, shown


def image_features(path: str, *image_sets: list, batch: int = 64) -> list:
    """Per image set, an ``(N, tokens * hidden)`` float tensor: each frame's vision-tower output tokens,
    concatenated (the checkpoint is loaded once for all the sets)."""
    from svll.modeling.freeze import vision_tower
    from svll.modeling.loading import load_model_and_processor

    model, processor = load_model_and_processor(path)
    model.eval()
    visual = vision_tower(model)
    return [_tower_tokens(visual, processor, images, batch) for images in image_sets]


def _tower_tokens(visual, processor, images: list, batch: int):
    import torch

    rows = []
    with torch.no_grad():
        for i in range(0, len(images), batch):
            chunk = images[i : i + batch]
            enc = processor.image_processor(images=chunk, return_tensors="pt")
            out = visual(enc["pixel_values"], grid_thw=enc["image_grid_thw"])
            tokens = getattr(out, "pooler_output", out)
            if isinstance(tokens, (tuple, list)):
                tokens = tokens[0]
            rows.append(tokens.reshape(len(chunk), -1).float())
    return torch.cat(rows)


def fit_probe(x_train, y_train, x_val, y_val, steps: int = 300) -> dict[str, float]:
    """One logistic regression per column of ``y`` (standardised inputs, L2 1e-3, Adam), scored on val."""
    import torch

    mu, sd = x_train.mean(0), x_train.std(0) + 1e-5
    x_train, x_val = (x_train - mu) / sd, (x_val - mu) / sd
    w = torch.zeros(x_train.shape[1], y_train.shape[1], requires_grad=True)
    b = torch.zeros(y_train.shape[1], requires_grad=True)
    opt = torch.optim.Adam([w, b], lr=1e-2)
    for _ in range(steps):
        opt.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(x_train @ w + b, y_train) + 1e-3 * (w**2).sum()
        loss.backward()
        opt.step()
    with torch.no_grad():
        pred, truth = (x_val @ w + b) > 0, y_val.bool()
        hits = (pred & truth).sum().item()
        return {
            "bit_accuracy": (pred == truth).float().mean().item(),
            "exact_sets": (pred == truth).all(1).float().mean().item(),
            "recall": hits / max(1, truth.sum().item()),
            "precision": hits / max(1, pred.sum().item()),
        }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoints", nargs="+", help="model directories or hub ids")
    parser.add_argument("--train-tasks", type=int, default=600, help="train-split search tasks (4 frames each)")
    parser.add_argument("--val-tasks", type=int, default=150, help="val-split search tasks scored")
    parser.add_argument("--image-size", type=int, default=112, help="frame side in pixels (default: 112)")
    args = parser.parse_args()
    if args.train_tasks < 1 or args.val_tasks < 1:
        parser.error("--train-tasks and --val-tasks must be >= 1")

    import torch

    from svll.sim.catalogue import RECEPTACLES

    torch.set_num_threads(1)
    types = list(RECEPTACLES)
    t0 = time.perf_counter()
    train_images, train_shown = room_frames("train", args.train_tasks, args.image_size)
    val_images, val_shown = room_frames("val", args.val_tasks, args.image_size)

    def labels(shown: list[tuple[str, ...]]) -> torch.Tensor:
        return torch.tensor([[t in s for t in types] for s in shown], dtype=torch.float32)

    y_train, y_val = labels(train_shown), labels(val_shown)
    print(f"{len(train_images)} train / {len(val_images)} val room frames, {len(types)} receptacle types; "
          f"a type is shown in {y_val.mean().item():.1%} of (frame, type) pairs ({time.perf_counter() - t0:.0f}s)")
    print("| checkpoint | (frame, type) right | whole set right | recall | precision |")
    print("|---|---:|---:|---:|---:|")
    for path in args.checkpoints:
        x_train, x_val = image_features(path, train_images, val_images)
        scores = fit_probe(x_train, y_train, x_val, y_val)
        print(f"| {path} | {scores['bit_accuracy']:.3f} | {scores['exact_sets']:.3f} | "
              f"{scores['recall']:.3f} | {scores['precision']:.3f} |")


if __name__ == "__main__":
    main()
