"""Tiny Qwen3-VL for offline tests: the real classes at test sizes, random weights."""

from __future__ import annotations

from wamcore.backbone.qwen_family import (
    special_token_ids,
    tiny_text_config_common,
    tiny_text_dims,
    tiny_tokenizer,
    tiny_vision_config,
    tiny_vocab_size,
)

#: both vision blocks feed a DeepStack merger, as in the transformers test suite
DEEPSTACK_VISUAL_INDEXES = (0, 1)


def tiny_config(hidden_size: int = 32, seed: int = 0):
    """``Qwen3VLConfig`` at test sizes: text width ``hidden_size``, 2 layers, vision tower
    (with DeepStack mergers) emitting the text width. ``seed`` is accepted for a uniform
    signature; a config has no randomness."""
    from transformers import Qwen3VLConfig

    del seed
    tok = tiny_tokenizer()
    dims = tiny_text_dims(hidden_size, 1.0, min_head_dim=8)
    text = tiny_text_config_common(dims, tiny_vocab_size(tok), None)
    text.update(pad_token_id=tok.pad_token_id)
    vision = tiny_vision_config(hidden_size)
    vision["deepstack_visual_indexes"] = list(DEEPSTACK_VISUAL_INDEXES)
    return Qwen3VLConfig(
        text_config=text,
        vision_config=vision,
        tie_word_embeddings=True,
        **special_token_ids(tok),
    )


def save_tiny_checkpoint(folder: str, hidden_size: int = 32, seed: int = 0) -> str:
    """Write a hub-like folder; ``BackboneSpec(adapter="qwen3vl", model=folder)`` loads it."""
    from wamcore_qwen3vl.adapter import Qwen3VLAdapter

    return Qwen3VLAdapter.save_tiny_checkpoint(folder, hidden_size, seed)
