"""Freeze rules: which parameters each stage trains."""

from __future__ import annotations

import types
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from svll.modeling.fastpath import is_patchify_conv, patch_embed_forward


@dataclass(frozen=True)
class TrainableSummary:
    """Parameter counts after a freeze rule was applied."""

    trainable: int
    frozen: int

    def __str__(self) -> str:
        total = self.trainable + self.frozen
        return f"trainable {self.trainable:,} / {total:,} parameters ({100 * self.trainable / max(total, 1):.1f}%)"


def vision_tower(model: nn.Module) -> nn.Module:
    """The vision encoder of a Qwen2-VL-family model (``model.model.visual`` or ``model.visual``)."""
    inner = getattr(model, "model", model)
    visual = getattr(inner, "visual", None) or getattr(model, "visual", None)
    if visual is None:
        raise ValueError(f"{type(model).__name__} has no vision tower named 'visual'")
    return visual


def _detach_output(_module: nn.Module, _inputs: tuple, output: torch.Tensor) -> torch.Tensor:
    return output.detach()


def _no_grad_forward(self: nn.Module, *args: Any, **kwargs: Any) -> Any:
    # Bound with types.MethodType (not a closure over a bound method) so that deepcopy rebinds it.
    with torch.no_grad():
        return type(self).forward(self, *args, **kwargs)


def _no_grad_patch_embed(self: nn.Module, hidden_states: torch.Tensor) -> torch.Tensor:
    """The patch embedding as the matmul it is (:func:`svll.modeling.fastpath.patch_embed_forward`), without autograd."""
    with torch.no_grad():
        return patch_embed_forward(self, hidden_states)


def run_without_grad(module: nn.Module) -> None:
    """Make ``module`` run under ``torch.no_grad()`` and return a detached output (idempotent).

    The instance's ``forward`` is wrapped, so hooks still run and nothing changes for callers: the
    module builds no autograd graph however its inputs arrive, and its output carries no ``grad_fn``
    even when an earlier hook marked it as requiring grad (``enable_input_require_grads`` does that
    for gradient checkpointing). A frozen patch embedding whose Conv3d only patchifies runs as the
    equivalent matmul (:func:`_no_grad_patch_embed`).
    """
    if getattr(module, "_svll_no_grad", False):
        return
    impl = _no_grad_patch_embed if is_patchify_conv(module) else _no_grad_forward
    module.forward = types.MethodType(impl, module)  # type: ignore[method-assign]
    module._svll_detach_hook = module.register_forward_hook(_detach_output)  # type: ignore[attr-defined]
    module._svll_no_grad = True  # type: ignore[attr-defined]


def run_with_grad(module: nn.Module) -> None:
    """Undo :func:`run_without_grad` (for a merger that trains after a stage that froze it)."""
    if not getattr(module, "_svll_no_grad", False):
        return
    del module.forward  # the class's forward shows through again
    module._svll_detach_hook.remove()  # type: ignore[attr-defined]
    module._svll_no_grad = False  # type: ignore[attr-defined]


def freeze_vision_encoder(model: nn.Module, *, train_merger: bool = True) -> TrainableSummary:
    """Freeze the vision encoder (patch embedding and blocks); optionally keep the merger trainable.

    Stages 1 and 2 train "the remaining multimodal architecture" (the paper): the language model and,
    by default, the vision-language merger. The frozen encoder also runs without autograd: the patch
    embedding and each block run under ``torch.no_grad()`` (:func:`run_without_grad`), so no graph is
    built and no activation is kept for a backward that never comes; with ``train_merger=False`` the
    merger runs so too.

    Returns:
        The trainable / frozen parameter counts of the whole model.
    """
    visual = vision_tower(model)
    for p in model.parameters():
        p.requires_grad_(True)
    for name, p in visual.named_parameters():
        if not (train_merger and name.startswith("merger.")):
            p.requires_grad_(False)
    for module in [visual.patch_embed, *visual.blocks]:
        run_without_grad(module)
    if train_merger:
        run_with_grad(visual.merger)
    else:
        run_without_grad(visual.merger)
    return count_parameters(model)


def apply_freeze(model: nn.Module, *, vision_encoder: bool = True, train_merger: bool = True) -> TrainableSummary:
    """The Stage 1/2 freeze rule: :func:`freeze_vision_encoder` (the paper's), or everything trains.

    ``vision_encoder=False`` trains the whole model, the vision encoder included: meant for a model
    built from random weights (the tiny CPU models), whose encoder has learnt nothing worth keeping.
    """
    if vision_encoder:
        return freeze_vision_encoder(model, train_merger=train_merger)
    visual = vision_tower(model)
    for p in model.parameters():
        p.requires_grad_(True)
    for module in [visual.patch_embed, *visual.blocks, visual.merger]:
        run_with_grad(module)
    return count_parameters(model)


def count_parameters(model: nn.Module) -> TrainableSummary:
    """Trainable and frozen parameter counts."""
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    frozen = sum(p.numel() for p in model.parameters() if not p.requires_grad)
    return TrainableSummary(trainable, frozen)
