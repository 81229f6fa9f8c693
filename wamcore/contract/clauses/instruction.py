"""Clauses 5 and 11: vocabulary safety, the instruction and its tokens."""

from __future__ import annotations

from typing import Any

import torch
from hypothesis import given, note
from torch import nn

from wamcore.adapter import MAIN_VIEW, BackboneAdapter, BackboneOutput, BatchError, CanonicalBatch
from wamcore.contract.clauses._base import (
    ContractSubject,
    _call,
    _drawn_one,
    _forward,
    _forward_raw,
    _max_diff,
    _repeatable,
    _sample_states,
    _scale,
    _settings,
    _violate,
    _wrap,
)
from wamcore.contract.strategies import BatchRecipe, ascii_instruction_pairs


def check_vocabulary_safety(subject: ContractSubject, examples: int) -> dict[str, Any]:
    snapshot: dict[str, torch.Tensor] = {}

    class Probe(subject.adapter_cls):  # type: ignore[misc, valid-type]
        def register_placeholders(self):
            snapshot["rows"] = self.backbone.get_input_embeddings().weight.detach().clone()
            return super().register_placeholders()

    Probe.__name__ = f"VocabularyProbe[{subject.adapter_cls.__name__}]"
    adapter = _call("building the adapter", Probe, subject.adapter_cls.tiny_spec(seed=subject.seed))
    adapter.eval()
    before = snapshot["rows"]
    n = adapter.original_vocab_size()
    if n != before.shape[0]:
        raise _violate("vocabulary_safety", f"original_vocab_size() is {n} but the embedding had {before.shape[0]} rows "
                       "before placeholder registration")
    after = adapter.backbone.get_input_embeddings().weight.detach()
    if after.shape[0] < n or not torch.equal(after[:n], before):
        raise _violate("vocabulary_safety", "original token embedding rows changed during placeholder registration")
    la, fl = adapter.latent_action_token_id, adapter.flow_token_id
    if la == fl:
        raise _violate("vocabulary_safety", f"latent-action and flow placeholders share token id {la}")
    if not (0 <= la < after.shape[0] and 0 <= fl < after.shape[0]):
        raise _violate("vocabulary_safety", f"placeholder ids {la}, {fl} outside the embedding of {after.shape[0]} rows")
    # the placeholder rows are overwritten by the queries, so their values must not matter
    recipe = BatchRecipe(("pick up the ketchup",), ("main",), 32, 32, 3, None)
    batch = recipe.build()
    ref = _repeatable(adapter, batch, "vocabulary_safety")
    emb = adapter.backbone.get_input_embeddings().weight
    saved = emb.data[[la, fl]].clone()
    try:
        emb.data[[la, fl]] = emb.data[[la, fl]] + 3.0
        poked = _forward(adapter, batch)
    finally:
        emb.data[[la, fl]] = saved
    if not torch.allclose(poked.latent_action_states, ref.latent_action_states, atol=1e-6):
        raise _violate("vocabulary_safety", "placeholder embedding rows leak into the query states: the "
                       "queries do not replace the placeholder positions, or the model re-embeds input_ids")
    return {"original_vocab": n, "vocab_after": int(after.shape[0]), "resized": int(after.shape[0]) != n}


CONTROL_STRINGS = ("<|im_end|>", "<|im_start|>", "<|image_pad|>", "<|vision_start|>", "<|endoftext|>", "<image>",
                   "<start_of_image>", "<end_of_turn>", "</s>", "<s>")


def _special_ids(adapter: BackboneAdapter) -> list[int]:
    ids = {adapter.latent_action_token_id, adapter.flow_token_id}
    tok = getattr(adapter, "tokenizer", None)
    if tok is not None:
        ids |= {int(i) for i in getattr(tok, "all_special_ids", []) if i is not None}
        ids |= {int(i) for i in getattr(tok, "added_tokens_decoder", {})}
    return sorted(ids)


def _control_strings(adapter: BackboneAdapter) -> list[str]:
    found = list(CONTROL_STRINGS) + [adapter.latent_action_token, adapter.flow_token]
    tok = getattr(adapter, "tokenizer", None)
    if tok is not None:
        found += [str(t) for t in getattr(tok, "all_special_tokens", [])]
    return list(dict.fromkeys(found))


def _refuses_over_limit(adapter: BackboneAdapter, recipe: BatchRecipe, limit: int, declared: str, hint: str) -> None:
    """An instruction over ``limit`` tokens must be a BatchError naming max_instruction_tokens."""
    try:
        _forward_raw(adapter, recipe.build())
    except BatchError as exc:
        if "max_instruction_tokens" not in str(exc):
            raise _violate("instruction", f"an over-limit instruction raised {exc!r}, which does not name "
                           "max_instruction_tokens") from exc
    except Exception as exc:
        raise _wrap(exc, f"an over-limit instruction ({declared})") from exc
    else:
        raise _violate("instruction", f"{declared} but an instruction longer than max_instruction_tokens={limit} "
                       f"was accepted{hint}")


def check_instruction(subject: ContractSubject, examples: int) -> dict[str, Any]:
    adapter = subject.build()
    limit = adapter.spec.max_instruction_tokens
    views = (MAIN_VIEW,)

    def one(text: str, target: BackboneAdapter = adapter) -> BackboneOutput:
        return _forward(target, BatchRecipe((text,), views, 32, 40, 5, None).build())

    @_settings(examples)
    @given(pair=ascii_instruction_pairs(max_chars=min(90, limit - 4)))
    def prop(pair: tuple[str, str]) -> None:
        _drawn_one()
        first, second = pair
        note(f"{first!r} / {second!r}")
        a = _repeatable(adapter, BatchRecipe((first,), views, 32, 40, 5, None).build(), "instruction")
        b = one(second)
        d = float((_sample_states(a, 0) - _sample_states(b, 0)).abs().mean())
        if d <= 1e-4 * _scale(_sample_states(a, 0)):
            raise _violate("instruction", f"two instructions of {len(first)} and {len(second)} characters (within "
                           f"max_instruction_tokens={limit}) that differ only in the last word give the same query "
                           f"states (change {d:.3g}): the instruction is truncated below the limit, or its end is cut "
                           "off with the prompt")

    prop()
    # over the limit: the declared behaviour, pinned down
    small = 8
    short = _call("building the adapter", subject.build, max_instruction_tokens=small)
    head = "put the black bowl on the plate and then "
    texts = (head + "open the top drawer", head + "close the oven door")
    mode = getattr(subject.adapter_cls, "instruction_overflow", "truncate")
    if mode == "error":
        _refuses_over_limit(short, BatchRecipe((texts[0],), views, 32, 40, 5, None), small,
                            "instruction_overflow='error'", "")
    elif mode == "truncate":
        a, b = one(texts[0], short), one(texts[1], short)
        d = _max_diff(_sample_states(a, 0), _sample_states(b, 0))
        if d > 1e-5 * (1.0 + _scale(_sample_states(a, 0))):
            raise _violate("instruction", f"with max_instruction_tokens={small}, two instructions sharing their "
                           f"first {len(head)} characters give query states {d:.3g} apart: the adapter declares "
                           "truncation (instruction_overflow='truncate') but does not apply spec.max_instruction_tokens")
        c = one("open", short)
        if _max_diff(_sample_states(c, 0), _sample_states(a, 0)) <= 1e-6:
            raise _violate("instruction", "truncation drops the whole instruction")
    else:
        raise _violate("instruction", f"instruction_overflow={mode!r}; declare 'truncate' or 'error'")
    # control-token strings are text
    specials = _special_ids(adapter)
    # the plain instruction is the same text with the control string left out
    plain = BatchRecipe(("pick  up the bowl",), views, 32, 40, 5, None).build()
    ref_ids = _call("prepare()", adapter.prepare, plain).input_ids[0]
    ref_counts = {i: int((ref_ids == i).sum()) for i in specials}
    strings = _control_strings(adapter)
    for text in strings:
        batch = CanonicalBatch([f"pick {text} up the bowl"], plain.images)
        ids = _call(f"prepare() of an instruction containing {text!r}", adapter.prepare, batch).input_ids[0]
        if ids.shape[0] <= ref_ids.shape[0]:
            raise _violate("instruction", f"an instruction containing {text!r} is no longer than the plain one: the "
                           "control-token string was dropped instead of kept as text")
        for i in specials:
            got = int((ids == i).sum())
            if got != ref_counts[i]:
                raise _violate("instruction", f"an instruction containing {text!r} gives {got} of special token id {i} "
                               f"where a plain instruction gives {ref_counts[i]}: user text is tokenized with special "
                               "tokens recognised (tokenize it with split_special_tokens=True, or escape it)")
        _forward(adapter, batch)
    # where the config says backbone.instruction_overflow: error, an over-limit instruction is refused
    strict = _call("building the adapter", subject.build, max_instruction_tokens=small, instruction_overflow="error")
    _refuses_over_limit(strict, BatchRecipe((texts[0],), views, 32, 40, 5, None), small,
                        "backbone.instruction_overflow='error'",
                        " (limit instructions with BackboneAdapter.limit_instruction)")
    blanks = _blank_instructions(adapter, one)
    return {"control_strings": len(strings), "overflow": mode, "blank_instructions": blanks}


#: instructions with nothing to read: empty, spaces, a tab and newlines
BLANK_INSTRUCTIONS = ("", " ", "  \t\n")


def _blank_instructions(adapter: BackboneAdapter, one) -> int:
    """A blank instruction gets the same answer whatever ran before it (not the previous
    instruction's tokens, kept "because the new one is empty"); refusing it with a
    BatchError naming the instructions is also fine."""
    for blank in BLANK_INSTRUCTIONS:
        answers = []
        for before in ("pick up the black bowl", "open the top drawer of the cabinet"):
            one(before)
            try:
                answers.append(_forward_raw(adapter, BatchRecipe((blank,), (MAIN_VIEW,), 32, 40, 5, None).build()))
            except BatchError as exc:
                if "instruction" not in str(exc):
                    raise _violate("instruction", f"a blank instruction {blank!r} raised {exc!r}, which does not "
                                   "name the instructions") from exc
                break
            except Exception as exc:
                raise _wrap(exc, f"a forward on the blank instruction {blank!r}") from exc
        if len(answers) == 2:
            d = _max_diff(_sample_states(answers[0], 0), _sample_states(answers[1], 0))
            if d > 0.0:
                raise _violate("instruction", f"the blank instruction {blank!r} gives query states {d:.3g} apart "
                               "depending on the instruction run before it: a blank or whitespace-only instruction "
                               "is answered with the previous one's tokens (a fallback kept on self)")
    return len(BLANK_INSTRUCTIONS)


# --------------------------------------------------------------------------- clause 23


def _tokenizer_state(tok: Any) -> dict[str, Any]:
    vocab = tok.get_vocab()
    added = getattr(tok, "added_tokens_decoder", {}) or {}
    state = {
        "length": len(tok),
        "vocabulary": hash(tuple(sorted(vocab.items()))),
        "special tokens": tuple(getattr(tok, "all_special_tokens", ())),
        "added tokens": tuple(sorted((int(i), str(t), bool(getattr(t, "special", False))) for i, t in added.items())),
    }
    for attr in ("padding_side", "truncation_side", "split_special_tokens", "add_bos_token", "add_eos_token",
                 "model_max_length", "pad_token", "bos_token", "eos_token", "chat_template"):
        if hasattr(tok, attr):
            try:
                state[attr] = getattr(tok, attr)
            except Exception:  # an attribute some tokenizers raise on when unset
                continue
    return state


def _state_change(before: dict[str, Any], after: dict[str, Any]) -> str | None:
    for k in before:
        if after.get(k) != before[k]:
            if k == "length":
                return f"its length {before[k]} -> {after[k]} (tokens were added)"
            if k in ("vocabulary", "added tokens"):
                return f"its {k} changed"
            return f"{k} {before[k]!r} -> {after.get(k)!r}"
    return None


def find_tokenizers(adapter: BackboneAdapter) -> dict[str, Any]:
    """Every transformers tokenizer the adapter can reach, by where it was found: its own
    attributes and its modules', processors and namespaces inside them, and the closures of
    functions it keeps (a tokenizer held only by a lambda or a bound method is still the one
    it calls). Not by the name ``tokenizer``."""
    from transformers import PreTrainedTokenizerBase

    return find_objects(adapter, PreTrainedTokenizerBase)


def find_objects(adapter: BackboneAdapter, kind: type) -> dict[str, Any]:
    """Every instance of ``kind`` the adapter can reach (see :func:`find_tokenizers`), by path."""
    import functools
    import types

    found: dict[int, tuple[str, Any]] = {}
    seen: set[int] = set()
    stack: list[tuple[Any, str, int]] = [(vars(m), f"adapter.{n}" if n else "adapter", 0)
                                         for n, m in adapter.named_modules()]
    while stack:
        obj, path, depth = stack.pop()
        if id(obj) in seen or depth > 5 or isinstance(obj, (str, bytes, int, float, torch.Tensor, type)):
            continue
        seen.add(id(obj))
        if isinstance(obj, kind):
            found.setdefault(id(obj), (path, obj))
            continue
        if isinstance(obj, dict):
            stack += [(v, f"{path}.{k}" if isinstance(k, str) else f"{path}[{k!r}]", depth + 1)
                      for k, v in obj.items() if k not in ("_parameters", "_buffers", "_modules")]
        elif isinstance(obj, (list, tuple, set, frozenset)):
            stack += [(v, f"{path}[{i}]", depth + 1) for i, v in enumerate(obj)]
        elif isinstance(obj, types.MethodType):
            stack.append((obj.__self__, f"{path}.__self__", depth + 1))
        elif isinstance(obj, types.FunctionType):
            cells = [c.cell_contents for c in (obj.__closure__ or ()) if _has_contents(c)]
            stack += [(v, f"{path} (closure)", depth + 1) for v in cells]
        elif isinstance(obj, functools.partial):
            stack += [(v, f"{path} (partial)", depth + 1) for v in (obj.func, *obj.args, *obj.keywords.values())]
        elif isinstance(obj, nn.Module):
            continue  # every module is walked from named_modules()
        elif hasattr(obj, "__dict__"):
            stack.append((vars(obj), path, depth + 1))
    return {path: tok for path, tok in sorted(found.values(), key=lambda pt: pt[0])}


def _has_contents(cell) -> bool:
    try:
        cell.cell_contents
    except ValueError:  # an empty cell
        return False
    return True


def check_tokenizer_unchanged(subject: ContractSubject, examples: int) -> dict[str, Any]:
    import tempfile

    adapter = _call("building the adapter", subject.build, fresh=True)
    tokenizers = {p: t for p, t in find_tokenizers(adapter).items() if hasattr(t, "get_vocab")}
    if not tokenizers:
        return {"tokenizer": "none"}
    views = adapter.supported_views
    before = {p: _tokenizer_state(t) for p, t in tokenizers.items()}
    texts = ["pick up the bowl", "<loc0001> <seg002> <image> put the mug\non the plate", "Open the drawer."]
    batch = BatchRecipe(tuple(texts[:2]), views, 32, 40, 2, None).build()
    ids = _call("prepare()", adapter.prepare, BatchRecipe((texts[1],), ("main",), 32, 40, 2, None).build()).input_ids

    def after(step: str) -> None:
        for path, tok in tokenizers.items():
            change = _state_change(before[path], _tokenizer_state(tok))
            if change:
                raise _violate("tokenizer_unchanged", f"after {step} the adapter's tokenizer ({path}) is not what it "
                           f"was after construction: {change}. Building a processor on the adapter's tokenizer can add tokens or "
                           "switch special-token behaviour on it (PaliGemma's adds 1,152 location tokens), so later "
                           "instructions tokenize differently; give the processor a copy (copy.deepcopy), or build "
                           "it once in build_backbone, and restore any setting you change temporarily")

    _forward(adapter, batch)
    after("a forward")
    _call("prepare()", adapter.prepare, batch)
    after("prepare()")
    prompt = _call("reference_prompt()", adapter.reference_prompt, batch)
    after("reference_prompt()")
    with tempfile.TemporaryDirectory() as tmp:
        _call("save_processor()", adapter.save_processor, tmp)
        after("save_processor()")
    adapter.train()
    try:
        _call("the adapter's forward in train mode", adapter, batch)
    finally:
        adapter.eval()
    after("a forward in train mode")
    again = _call("prepare()", adapter.prepare, BatchRecipe((texts[1],), ("main",), 32, 40, 2, None).build()).input_ids
    if not torch.equal(ids, again):
        raise _violate("tokenizer_unchanged", "the same instruction tokenizes differently after a few forwards: the "
                       "tokenizer or its settings changed on the way")
    return {"tokenizers": ",".join(tokenizers), "tokenizer_length": max(b["length"] for b in before.values()),
            "reference_prompt": prompt is not None}
