"""Tiny, randomly initialised Qwen2.5-VL models with an offline processor.

Nothing here touches the network: the tokenizer is a byte-level BPE trained with ``tokenizers`` on
the action vocabulary, object types and prompt words, carrying Qwen's special tokens; the image
processor is Qwen2-VL's PIL backend limited to small images; the chat template is Qwen2.5-VL's. The
result is saved with ``save_pretrained`` and loads through :func:`svll.modeling.load_model_and_processor`
exactly like a real checkpoint.

Constraints the config must meet (each silently breaks the model otherwise): ``mrope_section`` sums to
``head_dim / 2``; ``fullatt_block_indexes`` lie inside the vision depth; the image/video/vision-start/end
token ids equal the tokenizer's; vision ``out_hidden_size`` equals the text ``hidden_size``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Literal

import torch
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import PreTrainedTokenizerFast, Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

from svll.actions import NO_ARG_VERBS, OBJECT_TYPES, VERBS, Action, to_embodied_reasoner
from svll.data.prompts import EMPTY_HISTORY, HISTORY_PREFIX, QUESTION, SYSTEM_PROMPT, TASK_PREFIX
from svll.modeling.processor import QWEN2_5_VL_CHAT_TEMPLATE, SvllQwen2_5_VLImageProcessor

TinySize = Literal["xs", "s", "m"]

QWEN_SPECIAL_TOKENS = [
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|object_ref_start|>",
    "<|object_ref_end|>",
    "<|box_start|>",
    "<|box_end|>",
    "<|quad_start|>",
    "<|quad_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|vision_pad|>",
    "<|image_pad|>",
    "<|video_pad|>",
]


@dataclass(frozen=True)
class TinySpec:
    """Shape of a tiny model. ``head_dim = hidden / heads``; ``mrope_section`` sums to ``head_dim / 2``."""

    hidden: int
    layers: int
    heads: int
    kv_heads: int
    intermediate: int
    mrope_section: tuple[int, int, int]
    vision_hidden: int
    vision_depth: int
    vision_heads: int
    vision_intermediate: int
    fullatt_blocks: tuple[int, ...]


TINY_SPECS: dict[str, TinySpec] = {
    # 0.30M parameters: a smoke-test model (trains a 4 x 256-token batch in tens of ms on 2 cores).
    "xs": TinySpec(64, 2, 4, 2, 128, (2, 3, 3), 32, 2, 2, 64, (1,)),
    # 1.33M parameters: 3-4x the xs model's forward+backward time per batch on a CPU core.
    "s": TinySpec(128, 4, 4, 2, 384, (4, 6, 6), 64, 2, 2, 128, (1,)),
    # 4.92M parameters: slower, learns more.
    "m": TinySpec(256, 4, 8, 4, 768, (4, 6, 6), 128, 4, 4, 256, (1, 3)),
}

# Tiny models see small frames: 56x56 to 112x112 pixels, i.e. 4 to 16 merged image tokens per image.
TINY_MIN_PIXELS = 56 * 56
TINY_MAX_PIXELS = 112 * 112


def tokenizer_corpus() -> list[str]:
    """Texts the tiny tokenizer is trained on: prompts, the action vocabulary, object types, ER phrasing."""
    texts = [SYSTEM_PROMPT, TASK_PREFIX, HISTORY_PREFIX + EMPTY_HISTORY + ".", QUESTION]
    args_needed = [v for v in VERBS if v not in NO_ARG_VERBS]
    for obj in OBJECT_TYPES:
        for verb in args_needed:
            action = Action(verb, obj)
            texts.append(action.text)
            texts.append(to_embodied_reasoner(action))
        texts.append(f"find the {obj} and put it in the {obj}. Can you pick up the {obj}? turn on the {obj}")
    for verb in VERBS:
        if verb in NO_ARG_VERBS:
            texts.append(Action(verb).text)
            texts.append(to_embodied_reasoner(Action(verb)))
    texts.append("<DecisionMaking></DecisionMaking> I see I need to first then Please help me could you")
    # Repetition gives frequent units (verbs, brackets, common words) their own merges.
    return texts * 3


def build_tiny_tokenizer(vocab_size: int = 2048) -> PreTrainedTokenizerFast:
    """A byte-level BPE tokenizer (never produces unknown tokens) with Qwen's special tokens."""
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=QWEN_SPECIAL_TOKENS,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(tokenizer_corpus(), trainer)
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
        additional_special_tokens=QWEN_SPECIAL_TOKENS[1:],
        model_max_length=32768,
        padding_side="right",
    )
    fast.chat_template = QWEN2_5_VL_CHAT_TEMPLATE
    return fast


def build_tiny_processor(vocab_size: int = 2048) -> SvllQwen2_5_VLImageProcessor:
    """The offline processor: tiny tokenizer + small-pixel Qwen2-VL image processor + chat template."""
    tokenizer = build_tiny_tokenizer(vocab_size)
    image_processor = Qwen2VLImageProcessorPil(
        min_pixels=TINY_MIN_PIXELS, max_pixels=TINY_MAX_PIXELS, patch_size=14, merge_size=2, temporal_patch_size=2
    )
    return SvllQwen2_5_VLImageProcessor(
        image_processor=image_processor, tokenizer=tokenizer, chat_template=QWEN2_5_VL_CHAT_TEMPLATE
    )


def tiny_config(size: TinySize, tokenizer: PreTrainedTokenizerFast) -> Qwen2_5_VLConfig:
    """A ``Qwen2_5_VLConfig`` of the given size whose token ids agree with ``tokenizer``."""
    if size not in TINY_SPECS:
        raise ValueError(f"unknown tiny size {size!r}; choose one of {sorted(TINY_SPECS)}")
    spec = TINY_SPECS[size]
    head_dim = spec.hidden // spec.heads
    assert sum(spec.mrope_section) * 2 == head_dim, "mrope_section must sum to head_dim / 2"
    assert all(i < spec.vision_depth for i in spec.fullatt_blocks), "full-attention blocks outside the vision depth"
    ids = tokenizer.convert_tokens_to_ids
    return Qwen2_5_VLConfig(
        text_config=dict(
            vocab_size=len(tokenizer),
            hidden_size=spec.hidden,
            intermediate_size=spec.intermediate,
            num_hidden_layers=spec.layers,
            num_attention_heads=spec.heads,
            num_key_value_heads=spec.kv_heads,
            max_position_embeddings=4096,
            rope_parameters={"rope_type": "default", "mrope_section": list(spec.mrope_section), "rope_theta": 10000.0},
            bos_token_id=ids("<|endoftext|>"),
            eos_token_id=ids("<|im_end|>"),
            pad_token_id=ids("<|endoftext|>"),
        ),
        vision_config=dict(
            depth=spec.vision_depth,
            hidden_size=spec.vision_hidden,
            intermediate_size=spec.vision_intermediate,
            num_heads=spec.vision_heads,
            patch_size=14,
            spatial_merge_size=2,
            temporal_patch_size=2,
            window_size=112,
            out_hidden_size=spec.hidden,
            fullatt_block_indexes=list(spec.fullatt_blocks),
        ),
        image_token_id=ids("<|image_pad|>"),
        video_token_id=ids("<|video_pad|>"),
        vision_start_token_id=ids("<|vision_start|>"),
        vision_end_token_id=ids("<|vision_end|>"),
        tie_word_embeddings=False,
    )


def build_tiny_model(
    size: TinySize = "xs", seed: int = 0
) -> tuple[Qwen2_5_VLForConditionalGeneration, SvllQwen2_5_VLImageProcessor]:
    """Build a randomly initialised tiny Qwen2.5-VL and its processor, in memory.

    Args:
        size: ``"xs"`` (0.30M parameters), ``"s"`` (1.33M) or ``"m"`` (4.92M).
        seed: seeds the weight initialisation (the tokenizer is deterministic).

    Returns:
        ``(model, processor)``; the model is in float32 and eval mode.
    """
    processor = build_tiny_processor()
    config = tiny_config(size, processor.tokenizer)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = Qwen2_5_VLForConditionalGeneration(config)
    model.generation_config.eos_token_id = config.text_config.eos_token_id
    model.generation_config.pad_token_id = config.text_config.pad_token_id
    model.generation_config.bos_token_id = config.text_config.bos_token_id
    return model.eval(), processor


def save_tiny_model(out_dir: str | os.PathLike[str], size: TinySize = "xs", seed: int = 0) -> str:
    """Build a tiny model (see :func:`build_tiny_model`) and ``save_pretrained`` it with its processor."""
    model, processor = build_tiny_model(size, seed)
    out = os.fspath(out_dir)
    os.makedirs(out, exist_ok=True)
    model.save_pretrained(out)
    processor.save_pretrained(out)
    return out
