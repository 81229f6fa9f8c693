"""SmolVLM at test sizes: the real transformers classes, random weights, a byte-level
tokenizer carrying SmolVLM's special tokens.

Only the text hidden size is free (the contract suite asks for 16, 32, 48 and 64). The
vision tower is fixed and small: SigLIP-style, patch 8, two layers, width 32; the
connector's pixel shuffle (scale factor 2) maps its output to the text width.
"""

from __future__ import annotations

import os

from wamcore.io import atomic_folder

#: SmolVLM's chat and image markup (the hub tokenizer has all of them)
SPECIAL_TOKENS = (
    "<|im_start|>",
    "<|im_end|>",
    "<end_of_utterance>",
    "<fake_token_around_image>",
    "<global-img>",
    "<image>",
)
PAD_TOKEN = "<|im_end|>"
PATCH_SIZE = 8
SCALE_FACTOR = 2
#: the largest square image the tiny vision tower has position embeddings for
VISION_IMAGE_SIZE = 64
#: the hub checkpoint normalises with 0.5 / 0.5, the class defaults; the tiny preset uses
#: other values, different per channel, so the contract can tell a processor read from the
#: checkpoint from one built with defaults (and RGB from BGR)
IMAGE_MEAN = (0.45, 0.5, 0.55)
IMAGE_STD = (0.25, 0.3, 0.35)


#: SmolVLM's chat template (the hub checkpoint's), so the contract builds the reference
#: prompt from the tiny checkpoint's own files
CHAT_TEMPLATE = (
    "<|im_start|>{% for message in messages %}{{message['role'] | capitalize}}"
    "{% if message['content'][0]['type'] == 'image' %}{{':'}}{% else %}{{': '}}{% endif %}"
    "{% for line in message['content'] %}{% if line['type'] == 'text' %}{{line['text']}}"
    "{% elif line['type'] == 'image' %}{{ '<image>' }}{% endif %}{% endfor %}<end_of_utterance>\n{% endfor %}"
    "{% if add_generation_prompt %}{{ 'Assistant:' }}{% endif %}"
)


def tiny_tokenizer():
    """Byte-level BPE without merges: ids 0..5 are the special tokens, then the 256 byte
    symbols in sorted order. There are no spare ids: the tiny vocabulary has exactly
    ``len(tokenizer)`` rows, so the adapter must grow it for its placeholders."""
    from wamcore.backbone.tokenizer import build_byte_tokenizer

    tok = build_byte_tokenizer(SPECIAL_TOKENS, pad_token=PAD_TOKEN)
    tok.chat_template = CHAT_TEMPLATE
    return tok


def tiny_image_processor():
    """The real ``SmolVLMImageProcessorPil`` (no torchvision), one global image per view."""
    from transformers.models.smolvlm.image_processing_pil_smolvlm import SmolVLMImageProcessorPil

    return SmolVLMImageProcessorPil(
        do_image_splitting=False,
        size={"longest_edge": VISION_IMAGE_SIZE},
        max_image_size={"longest_edge": VISION_IMAGE_SIZE},
        image_mean=list(IMAGE_MEAN),
        image_std=list(IMAGE_STD),
    )


def tiny_config(hidden_size: int = 32):
    """``SmolVLMConfig`` with a Llama text tower of width ``hidden_size`` (a multiple of 8,
    at least 16): 2 layers, 4 query heads, 2 key/value heads."""
    from transformers import SmolVLMConfig

    if not isinstance(hidden_size, int) or hidden_size < 16 or hidden_size % 8:
        raise ValueError(f"backbone.preset_hidden_size must be a multiple of 8 and at least 16, got {hidden_size!r}")
    tok = tiny_tokenizer()
    return SmolVLMConfig(
        text_config=dict(
            model_type="llama",
            vocab_size=len(tok),
            hidden_size=hidden_size,
            intermediate_size=37,
            num_hidden_layers=2,
            num_attention_heads=4,
            num_key_value_heads=2,
            max_position_embeddings=1024,
            rms_norm_eps=1e-5,
            pad_token_id=tok.pad_token_id,
            tie_word_embeddings=False,
        ),
        vision_config=dict(
            hidden_size=32,
            intermediate_size=37,
            num_hidden_layers=2,
            num_attention_heads=4,
            image_size=VISION_IMAGE_SIZE,
            patch_size=PATCH_SIZE,
        ),
        scale_factor=SCALE_FACTOR,
        image_token_id=tok.convert_tokens_to_ids("<image>"),
        tie_word_embeddings=False,
    )


def _seeded(build, seed: int):
    import torch

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build()


def build_tiny_model(hidden_size: int = 32, seed: int = 0, attn_implementation: str = "sdpa"):
    """``SmolVLMModel`` from the tiny config, weights drawn from ``seed`` (float32)."""
    from transformers import SmolVLMModel

    config = tiny_config(hidden_size)
    config._attn_implementation = attn_implementation
    return _seeded(lambda: SmolVLMModel(config), seed)


def save_tiny_checkpoint(folder: str, hidden_size: int = 32, seed: int = 0) -> str:
    """Write a hub-like folder (``SmolVLMForConditionalGeneration`` safetensors, tokenizer,
    preprocessor config) whose base model equals ``build_tiny_model(hidden_size, seed)``.
    ``BackboneSpec(adapter="smolvlm", model=folder)`` loads it through ``from_pretrained``.
    The folder appears complete or not at all (written beside it, then renamed)."""
    from transformers import SmolVLMForConditionalGeneration

    folder = os.path.abspath(folder)
    if os.path.exists(folder) and (not os.path.isdir(folder) or os.listdir(folder)):
        raise FileExistsError(f"checkpoint folder {folder} exists and is not empty")
    base = build_tiny_model(hidden_size, seed)
    full = _seeded(lambda: SmolVLMForConditionalGeneration(tiny_config(hidden_size)), seed)
    full.model.load_state_dict(base.state_dict())
    with atomic_folder(folder, overwrite=True) as tmp:  # overwrite: only an empty folder gets here
        full.save_pretrained(tmp, safe_serialization=True)
        tiny_tokenizer().save_pretrained(tmp)
        tiny_image_processor().save_pretrained(tmp)
    return folder
