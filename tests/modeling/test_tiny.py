import json

import pytest
import torch
from transformers import AutoModelForImageTextToText

from svll.actions import OBJECT_TYPES
from svll.errors import ModelLoadError
from svll.modeling import (
    TINY_SPECS,
    SvllQwen2_5_VLImageProcessor,
    build_tiny_model,
    count_parameters,
    load_model_and_processor,
)
from svll.modeling.collate import StepEncoder, pad_batch


def test_reload_gives_identical_logits(tiny_model_dir, sample_steps):
    model, processor = build_tiny_model("xs", seed=0)
    # Bit for bit: the stock forwards on both sides (the fast path's rounding differs, tests/modeling/test_fastpath.py).
    reloaded, reprocessor = load_model_and_processor(str(tiny_model_dir), fast_path=False)
    assert isinstance(reprocessor, SvllQwen2_5_VLImageProcessor)
    enc = StepEncoder(processor, history="full")
    batch = pad_batch([enc.encode(s) for s in sample_steps[:3]], pad_token_id=processor.tokenizer.pad_token_id)
    batch2 = pad_batch(
        [StepEncoder(reprocessor, history="full").encode(s) for s in sample_steps[:3]],
        pad_token_id=reprocessor.tokenizer.pad_token_id,
    )
    for key in batch:
        assert torch.equal(batch[key], batch2[key]), key
    batch.pop("labels")
    with torch.no_grad():
        assert torch.equal(model(**batch).logits, reloaded.eval()(**batch).logits)


def test_plain_transformers_loads_it(tiny_model_dir):
    model = AutoModelForImageTextToText.from_pretrained(str(tiny_model_dir))
    assert type(model).__name__ == "Qwen2_5_VLForConditionalGeneration"


def test_token_ids_agree_with_tokenizer(tiny):
    model, processor = tiny
    tok = processor.tokenizer
    cfg = model.config
    assert cfg.image_token_id == tok.convert_tokens_to_ids("<|image_pad|>") == processor.image_token_id
    assert cfg.video_token_id == tok.convert_tokens_to_ids("<|video_pad|>")
    assert cfg.vision_start_token_id == tok.convert_tokens_to_ids("<|vision_start|>")
    assert cfg.vision_end_token_id == tok.convert_tokens_to_ids("<|vision_end|>")
    assert cfg.vision_config.out_hidden_size == cfg.text_config.hidden_size
    head_dim = cfg.text_config.hidden_size // cfg.text_config.num_attention_heads
    assert sum(cfg.text_config.rope_parameters["mrope_section"]) * 2 == head_dim
    assert max(cfg.vision_config.fullatt_block_indexes) < cfg.vision_config.depth
    assert tok.unk_token_id is None or tok.unk_token_id not in tok("Navigate(CounterTop)")["input_ids"]


def test_object_types_are_short_in_tokens(tiny):
    _, processor = tiny
    lengths = [len(processor.tokenizer(f"Pick({o})")["input_ids"]) for o in OBJECT_TYPES]
    assert max(lengths) <= 6, "the tiny tokenizer should have merged the action vocabulary"


def test_mm_token_type_ids_drive_3d_rope(tiny, sample_steps):
    model, processor = tiny
    enc = StepEncoder(processor, history="full")
    batch = pad_batch([enc.encode(sample_steps[0])], pad_token_id=processor.tokenizer.pad_token_id)
    batch.pop("labels")
    assert batch["mm_token_type_ids"].sum() > 0
    assert torch.equal(batch["mm_token_type_ids"].bool(), batch["input_ids"] == processor.image_token_id)
    with torch.no_grad():
        with_types = model(**batch).logits
        without = model(**{k: v for k, v in batch.items() if k != "mm_token_type_ids"}).logits
    # Without the token types the model falls back to 1-D positions: the logits must differ.
    assert not torch.allclose(with_types, without)


@pytest.mark.parametrize("size", sorted(TINY_SPECS))
def test_every_size_builds_and_runs(size, sample_steps):
    model, processor = build_tiny_model(size, seed=1)
    n = count_parameters(model).trainable
    assert 1e5 < n < 1e7
    batch = pad_batch(
        [StepEncoder(processor, history="blocked").encode(sample_steps[0])],
        pad_token_id=processor.tokenizer.pad_token_id,
    )
    out = model(**batch)
    assert torch.isfinite(out.loss)


def test_seed_changes_weights():
    a, _ = build_tiny_model("xs", seed=0)
    b, _ = build_tiny_model("xs", seed=1)
    c, _ = build_tiny_model("xs", seed=0)
    wa, wb, wc = (m.lm_head.weight for m in (a, b, c))
    assert not torch.equal(wa, wb)
    assert torch.equal(wa, wc)


def test_missing_model_path_is_a_clear_error(tmp_path):
    with pytest.raises(ModelLoadError, match="does not exist"):
        load_model_and_processor(str(tmp_path / "nope" / "model"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(ModelLoadError, match="no config.json"):
        load_model_and_processor(str(tmp_path / "empty"))


def test_processor_config_names_the_image_only_processor(tiny_model_dir):
    saved = json.loads((tiny_model_dir / "processor_config.json").read_text())
    assert saved["processor_class"] == "SvllQwen2_5_VLImageProcessor"


def test_checkpoint_in_the_stock_layout_loads_without_torchvision(tiny_model_dir, tmp_path):
    """A real Qwen2.5-VL checkpoint names the stock processor in preprocessor_config.json; the stock one
    needs a video processor (torchvision), so the loader must fall back to the image-only processor."""
    import shutil

    stock = tmp_path / "stock"
    shutil.copytree(tiny_model_dir, stock)
    saved = json.loads((stock / "processor_config.json").read_text())
    (stock / "processor_config.json").unlink()
    image_cfg = dict(saved["image_processor"])
    image_cfg.update(
        image_processor_type="Qwen2_5_VLImageProcessor", processor_class="Qwen2_5_VLProcessor",
        min_pixels=56 * 56, max_pixels=112 * 112,
    )
    (stock / "preprocessor_config.json").write_text(json.dumps(image_cfg))
    _, processor = load_model_and_processor(str(stock))
    assert hasattr(processor, "image_processor") and hasattr(processor, "tokenizer")
    assert processor.chat_template
    _, ours = load_model_and_processor(str(tiny_model_dir))
    msgs = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "Task: x"}]}]
    assert processor.apply_chat_template(msgs, tokenize=False) == ours.apply_chat_template(msgs, tokenize=False)


def test_processor_fallback_is_logged_with_what_failed(tiny_model_dir, monkeypatch, caplog):
    """The image-only fallback is never silent: a warning names the failure and what is used instead."""
    import logging

    import svll.modeling.loading as loading

    with caplog.at_level(logging.WARNING, logger="svll.modeling.loading"):
        assert isinstance(loading.load_processor(str(tiny_model_dir)), SvllQwen2_5_VLImageProcessor)
    assert not caplog.records  # svll's own layout: AutoProcessor builds it, nothing to say

    def broken(*args, **kwargs):
        raise ValueError("a processor config transformers cannot read")

    monkeypatch.setattr(loading.AutoProcessor, "from_pretrained", broken)
    with caplog.at_level(logging.WARNING, logger="svll.modeling.loading"):
        assert isinstance(loading.load_processor(str(tiny_model_dir)), SvllQwen2_5_VLImageProcessor)
    [record] = caplog.records
    message = record.getMessage()
    assert record.levelno == logging.WARNING and str(tiny_model_dir) in message
    assert "ValueError: a processor config transformers cannot read" in message
    assert "using svll's SvllQwen2_5_VLImageProcessor" in message
