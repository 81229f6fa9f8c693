"""The ``tiny`` preset: the real transformers classes at test sizes, random weights."""

from __future__ import annotations

#: TODO: the model's chat and image markup tokens (the hub tokenizer has them too)
SPECIAL_TOKENS: tuple[str, ...] = ("<|pad|>",)
PAD_TOKEN = "<|pad|>"


def tiny_tokenizer():
    """Byte-level BPE without merges: ids 0.. are ``SPECIAL_TOKENS``, then the 256 byte
    symbols (sorted, so ids are the same in every process). Any text tokenizes.

    ``build_byte_tokenizer(special_tokens, pad_token="<|pad|>", padding_side="left",
    bos_token=None, eos_token=None, add_bos_token=False)``: give ``bos_token`` /
    ``eos_token`` where the model has them, and ``add_bos_token=True`` where the hub
    tokenizer puts BOS first (Llama, Gemma), so the processor's ids carry it as the real
    ones do."""
    from wamcore.backbone.tokenizer import build_byte_tokenizer

    return build_byte_tokenizer(SPECIAL_TOKENS, pad_token=PAD_TOKEN)


#: the tiny image processor's normalisation: NOT the class defaults, and different per
#: channel, so a processor built from defaults (or fed BGR) cannot match the checkpoint
IMAGE_MEAN = (0.45, 0.5, 0.55)
IMAGE_STD = (0.25, 0.3, 0.35)


def tiny_config(hidden_size: int = 32):
    """TODO: the model's config at test sizes, text width ``hidden_size``."""
    raise NotImplementedError("tiny_config")


def build_tiny_model(hidden_size: int = 32, seed: int = 0, attn_implementation: str = "sdpa"):
    """TODO: the base model (the class without a language-model head) from ``tiny_config``,
    weights drawn from ``seed`` without touching the global random state
    (``torch.random.fork_rng``). A projection the model zero-initialises (a gate, a
    connector) makes the tiny model ignore its input: re-draw it from the seed."""
    raise NotImplementedError("build_tiny_model")
