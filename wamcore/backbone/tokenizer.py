"""A small byte-level tokenizer for tiny presets.

No hub vocabulary can be downloaded here, so the tiny presets build this one: byte-level
BPE with no merges (256 byte tokens, so any text, non-ASCII included, tokenizes) plus the
model's special tokens. It is a real ``PreTrainedTokenizerFast`` and saves and loads like
the hub tokenizers do.
"""

from __future__ import annotations

from typing import Mapping, Sequence

from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors
from transformers import PreTrainedTokenizerFast


def build_byte_tokenizer(
    special_tokens: Sequence[str],
    pad_token: str = "<|pad|>",
    padding_side: str = "left",
    bos_token: str | None = None,
    eos_token: str | None = None,
    add_bos_token: bool = False,
    named_tokens: Mapping[str, str] | None = None,
) -> PreTrainedTokenizerFast:
    """Byte-level tokenizer: ids 0..len(specials)-1 are the special tokens in order, then
    the 256 byte symbols. ``pad_token`` (and ``bos_token`` / ``eos_token`` where given) are
    added as special tokens if not listed. ``add_bos_token``: calls with
    ``add_special_tokens=True`` (a processor's) put ``bos_token`` first, as Llama- and
    Gemma-style tokenizers do; ``add_special_tokens=False`` never adds it.

    ``named_tokens``: attribute name -> token text, for the special tokens a processor reads
    by name (InternVL's ``context_image_token``, ``start_image_token``; SmolVLM's
    ``image_token``): each becomes ``tokenizer.<name>`` (and ``<name>_id``), is saved in
    ``tokenizer_config.json`` and comes back with ``AutoTokenizer.from_pretrained``, as on
    the hub. A text not in ``special_tokens`` is added after them."""
    if add_bos_token and not bos_token:
        raise ValueError("add_bos_token=True needs a bos_token")
    named = dict(named_tokens or {})
    for attr, text in named.items():
        if not isinstance(attr, str) or not attr.isidentifier() or not attr.endswith("_token"):
            raise ValueError(f"named_tokens: {attr!r} must be an identifier ending in '_token' (the attribute the "
                             "processor reads, e.g. 'context_image_token')")
        if not isinstance(text, str) or not text:
            raise ValueError(f"named_tokens[{attr!r}] must be the token's non-empty text, got {text!r}")
    special_tokens = list(dict.fromkeys([*special_tokens, *named.values()]))
    extra = [t for t in (bos_token, eos_token) if t]
    specials = list(dict.fromkeys([*special_tokens, *extra, pad_token]))
    vocab = {tok: i for i, tok in enumerate(specials)}
    for sym in sorted(pre_tokenizers.ByteLevel.alphabet()):  # the alphabet is a set: sort for stable ids
        vocab.setdefault(sym, len(vocab))
    core = Tokenizer(models.BPE(vocab=vocab, merges=[], fuse_unk=False))
    core.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)
    core.decoder = decoders.ByteLevel()
    if add_bos_token:
        bos = (bos_token, vocab[bos_token])
        core.post_processor = processors.TemplateProcessing(single=f"{bos_token} $A", pair=f"{bos_token} $A $B",
                                                            special_tokens=[bos])
    roles = {k: v for k, v in (("bos_token", bos_token), ("eos_token", eos_token)) if v}
    tok = PreTrainedTokenizerFast(tokenizer_object=core, pad_token=pad_token, padding_side=padding_side, **roles,
                                  **({"extra_special_tokens": named} if named else {}))
    tok.add_special_tokens({"additional_special_tokens": [t for t in specials if t != pad_token]})
    for attr, text in named.items():  # the names must survive the special-token update above
        if getattr(tok, attr, None) != text:
            raise RuntimeError(f"named token {attr}={text!r} did not reach the tokenizer (got {getattr(tok, attr, None)!r})")
    # special tokens must keep the ids given above
    for t in specials:
        assert tok.convert_tokens_to_ids(t) == vocab[t], t
    return tok
