"""Real Qwen2.5-VL shapes with random weights and svll's offline processor, for the GPU check.

The widths, depths, heads, vocabulary sizes, vision towers and image-processor settings are those of
the released checkpoints, copied from their hub files (2025 revisions):

- https://huggingface.co/Qwen/Qwen2.5-VL-3B-Instruct/blob/main/config.json and preprocessor_config.json
- https://huggingface.co/Qwen/Qwen2.5-VL-7B-Instruct/blob/main/config.json and preprocessor_config.json

The tokenizer is svll's offline one (:func:`svll.modeling.build_tiny_processor`, the one the tests
use); the embedding and LM-head matrices keep the real vocabulary size, so the tokenizer's ~2k ids
are the first rows of a 151,936-row (3B) or 152,064-row (7B) vocabulary, as Qwen's own checkpoints
keep more rows (151,936) than their tokenizer has ids (151,665). The image/video/vision token ids are
the offline tokenizer's (the model reads them from its config). Nothing here touches the network.
"""

from __future__ import annotations

import os
from typing import Any

# Qwen/Qwen2.5-VL-3B-Instruct, config.json + preprocessor_config.json.
QWEN2_5_VL_3B: dict[str, Any] = {
    "text": {
        "hidden_size": 2048, "intermediate_size": 11008, "num_hidden_layers": 36, "num_attention_heads": 16,
        "num_key_value_heads": 2, "vocab_size": 151936, "max_position_embeddings": 128000, "rms_norm_eps": 1e-6,
        "rope_theta": 1000000.0, "mrope_section": [16, 24, 24], "hidden_act": "silu", "tie_word_embeddings": True,
    },
    "vision": {
        "depth": 32, "hidden_size": 1280, "intermediate_size": 3420, "num_heads": 16, "in_chans": 3,
        "out_hidden_size": 2048, "patch_size": 14, "spatial_merge_size": 2, "temporal_patch_size": 2,
        "window_size": 112, "fullatt_block_indexes": [7, 15, 23, 31], "tokens_per_second": 2, "hidden_act": "silu",
    },
    "image_processor": {
        "min_pixels": 3136, "max_pixels": 12845056, "patch_size": 14, "merge_size": 2, "temporal_patch_size": 2,
        "image_mean": [0.48145466, 0.4578275, 0.40821073], "image_std": [0.26862954, 0.26130258, 0.27577711],
    },
}

# Qwen/Qwen2.5-VL-7B-Instruct, config.json + preprocessor_config.json (same vision tower and processor).
QWEN2_5_VL_7B: dict[str, Any] = {
    "text": {
        "hidden_size": 3584, "intermediate_size": 18944, "num_hidden_layers": 28, "num_attention_heads": 28,
        "num_key_value_heads": 4, "vocab_size": 152064, "max_position_embeddings": 128000, "rms_norm_eps": 1e-6,
        "rope_theta": 1000000.0, "mrope_section": [16, 24, 24], "hidden_act": "silu", "tie_word_embeddings": False,
    },
    "vision": {**QWEN2_5_VL_3B["vision"], "out_hidden_size": 3584},
    "image_processor": dict(QWEN2_5_VL_3B["image_processor"]),
}

SHAPES: dict[str, dict[str, Any]] = {"3b": QWEN2_5_VL_3B, "7b": QWEN2_5_VL_7B}


def shape_config(shape: str, tokenizer: Any) -> Any:
    """The ``Qwen2_5_VLConfig`` of ``shape`` (``"3b"`` / ``"7b"``) whose special-token ids are ``tokenizer``'s."""
    from transformers import Qwen2_5_VLConfig

    spec = SHAPES[shape]
    t = dict(spec["text"])
    ids = tokenizer.convert_tokens_to_ids
    mrope, theta, tie = t.pop("mrope_section"), t.pop("rope_theta"), t.pop("tie_word_embeddings")
    if len(tokenizer) > t["vocab_size"]:
        raise ValueError(f"tokenizer has {len(tokenizer)} ids, more than the {shape} vocabulary {t['vocab_size']}")
    return Qwen2_5_VLConfig(
        text_config=dict(
            **t,
            rope_parameters={"rope_type": "default", "mrope_section": mrope, "rope_theta": theta},
            bos_token_id=ids("<|endoftext|>"), eos_token_id=ids("<|im_end|>"), pad_token_id=ids("<|endoftext|>"),
            tie_word_embeddings=tie,
        ),
        vision_config=dict(spec["vision"]),
        image_token_id=ids("<|image_pad|>"), video_token_id=ids("<|video_pad|>"),
        vision_start_token_id=ids("<|vision_start|>"), vision_end_token_id=ids("<|vision_end|>"),
        tie_word_embeddings=tie,
    )


def shape_processor(shape: str) -> Any:
    """svll's offline processor (the tests' tokenizer) with ``shape``'s image-processor settings."""
    from svll.modeling import build_tiny_processor

    processor = build_tiny_processor()
    ip = processor.image_processor
    for key, value in SHAPES[shape]["image_processor"].items():
        setattr(ip, key, value)
    ip.size = {"shortest_edge": ip.min_pixels, "longest_edge": ip.max_pixels}
    return processor


def build_shape_model(shape: str, *, device: str = "cpu", dtype: str = "bfloat16",
                      attn_implementation: str = "sdpa") -> tuple[Any, Any]:
    """A randomly initialised model of ``shape`` on ``device`` (``"meta"``: no memory at all), and its processor."""
    import torch
    from transformers import Qwen2_5_VLForConditionalGeneration

    from svll.modeling import resolve_dtype

    processor = shape_processor(shape)
    config = shape_config(shape, processor.tokenizer)
    with torch.device(device):
        model = Qwen2_5_VLForConditionalGeneration._from_config(
            config, dtype=resolve_dtype(dtype), attn_implementation=attn_implementation)
    for key in ("eos_token_id", "pad_token_id", "bos_token_id"):
        setattr(model.generation_config, key, getattr(config.text_config, key))
    return model.eval(), processor


def save_shape_model(out_dir: str | os.PathLike[str], shape: str, *, device: str = "cpu",
                     dtype: str = "bfloat16", seed: int = 0) -> str:
    """Build a random ``shape`` model (on ``device``, e.g. ``cuda`` to initialise fast) and save it with its processor."""
    import torch

    torch.manual_seed(seed)
    model, processor = build_shape_model(shape, device=device, dtype=dtype)
    out = os.fspath(out_dir)
    os.makedirs(out, exist_ok=True)
    model.save_pretrained(out)
    processor.save_pretrained(out)
    del model
    return out


def parameter_counts(model: Any, lora_r: int = 16) -> dict[str, int]:
    """Parameters by part (works on the ``meta`` device), and the LoRA parameters of rank ``lora_r``
    on the language model's linear projections (svll's Stage 3 targets)."""
    import re

    import torch

    from svll.modeling import vision_tower
    from svll.modeling.lora import LANGUAGE_MODEL_LINEARS, lora_target_regex

    visual = vision_tower(model)
    merger = visual.merger
    n = {id(p): p.numel() for p in model.parameters()}  # tied weights counted once
    total = sum(n.values())
    vision = sum(n[id(p)] for p in visual.parameters())
    merger_n = sum(n[id(p)] for p in merger.parameters())
    regex = re.compile(lora_target_regex(model, LANGUAGE_MODEL_LINEARS))
    lora = sum(lora_r * (m.in_features + m.out_features) for name, m in model.named_modules()
               if isinstance(m, torch.nn.Linear) and regex.fullmatch(name))
    return {
        "total": total,
        "vision_encoder": vision - merger_n,
        "merger": merger_n,
        "language_model": total - vision,
        "stage12_trainable": total - (vision - merger_n),
        "stage3_lora": lora,
    }


def memory_estimate(counts: dict[str, int], shape: str, *, batch: int, tokens: int, gpus: int = 8,
                    gpu_gib: float = 80.0) -> dict[str, Any]:
    """Bytes one GPU needs per stage, from the parameter counts (bf16 weights, torch AdamW).

    Stages 1-2 (full fine-tuning, vision frozen): weights 2 B/param, gradients 2 B and AdamW's two
    moments 2 x 2 B (torch keeps them in the parameters' bf16) per trainable parameter; DDP keeps a
    bucket copy of the gradients (2 B per trainable parameter); FSDP / ZeRO-3 divide weights,
    gradients and moments by ``gpus``. Stage 3: the frozen weights plus LoRA in fp32 (weight,
    gradient, two moments: 16 B per LoRA parameter). Activations under gradient checkpointing: each
    decoder layer's input kept (``layers x batch x tokens x hidden x 2 B``; a Stage-3 row holds the
    prompt and both completions), plus one layer recomputed (``batch x tokens x (4 hidden + 3
    intermediate) x 2 B x 2`` for its forward and backward). An estimate: allocator slack, CUDA
    context (~0.5 GiB) and kernels' workspaces are left out; the measured steps say how far off it is.
    """
    t = SHAPES[shape]["text"]
    h, inter, layers = t["hidden_size"], t["intermediate_size"], t["num_hidden_layers"]
    act = layers * batch * tokens * h * 2 + batch * tokens * (4 * h + 3 * inter) * 2 * 2
    total, train, lora = counts["total"], counts["stage12_trainable"], counts["stage3_lora"]
    weights = 2 * total
    state12 = 2 * train + 4 * train
    gib = float(1 << 30)
    rows = {
        "stage12_one_gpu": weights + state12 + act,
        "stage12_ddp": weights + state12 + 2 * train + act,
        "stage12_sharded": (weights + state12) / gpus + act,
        "stage3_one_gpu": weights + 16 * lora + act,
        "stage3_ddp": weights + 16 * lora + 4 * lora + act,
    }
    out: dict[str, Any] = {k: round(v / gib, 1) for k, v in rows.items()}
    out["activations"] = round(act / gib, 2)
    out["fits"] = {k: v / gib < gpu_gib for k, v in rows.items()}
    out["assumptions"] = {"batch": batch, "tokens": tokens, "gpus": gpus, "gpu_gib": gpu_gib}
    return out
