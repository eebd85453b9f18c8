"""A frozen vision encoder's outputs, computed once per training step before training (Stages 1-2).

With ``freeze.vision_encoder`` (the paper's Stages 1-2) the patch embedding and the vision blocks never
change, so what they make of a step's frames is the same on every draw. :func:`encoder_features` computes
it once, while the training set is encoded (:func:`svll.modeling.encoded.encode_steps` with ``tower``):
the blocks' output, ``[P, hidden]`` per step, in the encoder's own window order. A training step then runs
only what trains: :func:`merged_embeddings` applies the merger (trainable in Stage 2 by default) and puts
the merged tokens back in image order, exactly as the encoder's own forward ends, and the batch reaches
the model as ``mm_encoder_outputs`` in place of ``pixel_values``.

Windows and full-attention pieces never cross images, so a batch's block outputs are its steps' block
outputs one after the other; the losses equal the pixel path's to float rounding (tests/modeling/test_tower_cache.py).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from svll.modeling.freeze import vision_tower

FEATURES_KEY = "vision_features"
"""The batch key (``[sum P, hidden]``) that carries encoder outputs in place of ``pixel_values``."""


def encoder_features(visual: nn.Module, pixel_values: torch.Tensor, grid_thw: torch.Tensor) -> torch.Tensor:
    """The vision blocks' output for these patches, before the merger.

    Args:
        visual: the (frozen) vision tower, ``model.model.visual``.
        pixel_values: ``[P, C·T·ps·ps]`` patches of one step's images.
        grid_thw: ``[N, 3]`` their grids.

    Returns:
        ``[P, hidden]`` in the tower's window order (what its merger reads), on the CPU (computed on the
        tower's device).
    """
    weight = next(visual.parameters())
    with torch.no_grad():
        out = visual(pixel_values.to(device=weight.device, dtype=weight.dtype), grid_thw=grid_thw.to(weight.device))
    return out.last_hidden_state.detach().cpu()


def _reverse_window_order(visual: Any, grid_thw: torch.Tensor) -> torch.Tensor:
    from transformers.models.qwen2_5_vl.modeling_qwen2_5_vl import get_vision_window_index

    window_index, _ = get_vision_window_index(grid_thw, spatial_merge_size=visual.spatial_merge_size,
                                              window_size=visual.window_size, patch_size=visual.patch_size, kwargs={})
    return torch.argsort(window_index)


def merged_embeddings(visual: nn.Module, features: torch.Tensor, grid_thw: torch.Tensor) -> list[torch.Tensor]:
    """The merger on cached encoder outputs, as the tower's forward ends: merged tokens per image, in order.

    Args:
        visual: the vision tower (its merger may train: gradients flow into it).
        features: ``[sum P, hidden]``, the batch's :func:`encoder_features` one step after another.
        grid_thw: ``[N, 3]``, the batch's images in order.

    Returns:
        one ``[P_i / merge², out_hidden]`` tensor per image.
    """
    merged = visual.merger(features.to(dtype=next(visual.merger.parameters()).dtype))
    merged = merged[_reverse_window_order(visual, grid_thw.cpu()).to(merged.device)]
    sizes = (grid_thw.prod(-1) // visual.spatial_merge_size**2).tolist()
    return list(torch.split(merged, sizes))


def features_to_encoder_outputs(model: nn.Module, inputs: dict[str, Any]) -> dict[str, Any]:
    """A batch with :data:`FEATURES_KEY` as the model takes it: ``mm_encoder_outputs`` from the merger, no
    pixels; other batches unchanged."""
    if FEATURES_KEY not in inputs:
        return inputs
    from svll.modeling.logprobs import image_encoder_outputs

    visual = vision_tower(getattr(model, "module", model))
    embeds = merged_embeddings(visual, inputs[FEATURES_KEY], inputs["image_grid_thw"])
    out = {k: v for k, v in inputs.items() if k not in (FEATURES_KEY, "pixel_values")}
    out["mm_encoder_outputs"] = image_encoder_outputs(embeds)
    return out
