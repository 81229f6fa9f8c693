"""MiniCPM-V 4.6 at test sizes: the real transformers classes, a byte-level tokenizer
with the model's special tokens, random weights.

Sizes follow shared/reference/backbones.md (text as the Qwen3.5 tiny config, vision
image 32 / patch 8 / intermediate 128 / insert_layer_id 0). Only the text hidden size is
free; head counts and head dims are fixed so any size from 16 up works.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from wamcore.io import atomic_folder

#: MiniCPM-V 4.6 markup (tokenizer ``extra_special_tokens`` of the hub checkpoint)
MARKUP_TOKENS = {
    "image_token": "<|image_pad|>",
    "video_token": "<|video_pad|>",
    "image_start_token": "<image>",
    "image_end_token": "</image>",
    "slice_start_token": "<slice>",
    "slice_end_token": "</slice>",
    "image_id_start_token": "<image_id>",
    "image_id_end_token": "</image_id>",
}
CHAT_TOKENS = ("<|endoftext|>", "<|im_start|>", "<|im_end|>")
PAD_TOKEN = "<|endoftext|>"
PATCH_SIZE = 8
#: the tiny preset's normalisation: not the image processor's class defaults (0.5 / 0.5, the
#: hub checkpoint's) and different per channel, so the contract can tell a processor read
#: from the checkpoint from one built with defaults, and RGB from BGR
IMAGE_MEAN = (0.45, 0.5, 0.55)
IMAGE_STD = (0.25, 0.3, 0.35)


def tiny_tokenizer():
    """Byte-level tokenizer with ChatML and MiniCPM-V markup tokens; the tiny vocabulary
    has exactly ``len(tokenizer)`` rows, so like the hub checkpoint there is no unused row."""
    from transformers import AutoTokenizer

    from wamcore.backbone.tokenizer import build_byte_tokenizer

    tok = build_byte_tokenizer([*CHAT_TOKENS, *MARKUP_TOKENS.values()], pad_token=PAD_TOKEN)
    # a save/load round trip is the public way to attach named markup tokens
    # (``tokenizer.image_token`` etc.), exactly as the hub tokenizer_config does
    with tempfile.TemporaryDirectory() as tmp:
        tok.save_pretrained(tmp)
        tok = AutoTokenizer.from_pretrained(tmp, extra_special_tokens=dict(MARKUP_TOKENS))
    for attr, text in MARKUP_TOKENS.items():
        assert getattr(tok, attr) == text, attr
    return tok


def tiny_config(hidden_size: int = 32, seed: int = 0):
    """``MiniCPMV4_6Config`` at test size with text hidden size ``hidden_size``.

    ``seed`` is accepted for a signature uniform with ``save_tiny_checkpoint``; a config
    holds no randomness.
    """
    from transformers import MiniCPMV4_6Config

    from wamcore.backbone.qwen_family import TINY_LINEAR_ATTENTION

    del seed
    if hidden_size < 8:
        raise ValueError(f"tiny MiniCPM-V: hidden_size must be >= 8, got {hidden_size}")
    tok = tiny_tokenizer()
    vocab = len(tok)
    text = dict(
        model_type="qwen3_5_text",
        vocab_size=vocab,
        hidden_size=hidden_size,
        intermediate_size=2 * hidden_size + 5,
        num_hidden_layers=2,
        # the real model interleaves 3 linear + 1 full; 2 layers keep one of each
        layer_types=["linear_attention", "full_attention"],
        num_attention_heads=4,
        num_key_value_heads=2,
        head_dim=8,
        **TINY_LINEAR_ATTENTION,
        max_position_embeddings=1024,
        rope_parameters={"rope_type": "default", "rope_theta": 10000.0, "partial_rotary_factor": 0.25},
        tie_word_embeddings=True,
        pad_token_id=tok.pad_token_id,
        eos_token_id=tok.convert_tokens_to_ids("<|im_end|>"),
    )
    vision = dict(
        model_type="minicpmv4_6_vision",
        hidden_size=32,
        intermediate_size=128,
        num_hidden_layers=2,
        num_attention_heads=4,
        image_size=32,
        patch_size=PATCH_SIZE,
    )
    return MiniCPMV4_6Config(
        text_config=text,
        vision_config=vision,
        insert_layer_id=0,
        image_size=64,
        image_token_id=tok.convert_tokens_to_ids(MARKUP_TOKENS["image_token"]),
        video_token_id=tok.convert_tokens_to_ids(MARKUP_TOKENS["video_token"]),
        tie_word_embeddings=True,
    )


def tiny_image_processor(image_size: int = 64):
    """The real MiniCPM-V 4.6 image processor (PIL backend: no torchvision needed)."""
    from transformers.models.minicpmv4_6 import MiniCPMV4_6ImageProcessorPil

    return MiniCPMV4_6ImageProcessorPil(
        patch_size=PATCH_SIZE, scale_resolution=image_size, slice_mode=False, use_image_id=True,
        image_mean=list(IMAGE_MEAN), image_std=list(IMAGE_STD),
    )


def build_tiny_model(
    hidden_size: int = 32,
    seed: int = 0,
    generation_head: bool = False,
    attn_implementation: str = "sdpa",
    dtype=None,
):
    """Random-weight model from ``tiny_config``; the weights depend only on ``seed``
    (initialised in float32, then cast). The global RNG is restored afterwards."""
    import torch
    from transformers import MiniCPMV4_6ForConditionalGeneration, MiniCPMV4_6Model

    config = tiny_config(hidden_size)
    kw = dict(attn_implementation=attn_implementation, dtype=torch.float32)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = MiniCPMV4_6Model._from_config(config, **kw)
    if generation_head:
        # the same base weights under the generation class (its lm_head is tied to the
        # embedding), so a saved checkpoint loads back to exactly the preset
        head = MiniCPMV4_6ForConditionalGeneration._from_config(config, **kw)
        head.model.load_state_dict(model.state_dict())
        head.tie_weights()
        model = head
    if dtype is not None:
        model = model.to(dtype)
    return model.eval()


def save_tiny_checkpoint(folder: str | os.PathLike, hidden_size: int = 32, seed: int = 0) -> Path:
    """Write a hub-like MiniCPM-V folder (ForConditionalGeneration weights, tokenizer,
    image-processor config) that ``BackboneSpec(model=folder)`` loads with
    ``from_pretrained``. Written to a temporary sibling, then renamed."""
    folder = Path(folder)
    if folder.exists() and any(folder.iterdir()):
        raise FileExistsError(f"save_tiny_checkpoint: folder {folder} exists and is not empty")
    with atomic_folder(folder, overwrite=True) as tmp:  # overwrite: only an empty folder gets here
        model = build_tiny_model(hidden_size, seed, generation_head=True)
        model.save_pretrained(tmp)
        tiny_tokenizer().save_pretrained(tmp)
        tiny_image_processor().save_pretrained(tmp)
    return folder
