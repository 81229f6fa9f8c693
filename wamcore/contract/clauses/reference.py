"""Clauses 17 and 20: the reference path, built by the suite from the checkpoint's own files.

The suite writes the tiny checkpoint (``save_tiny_checkpoint``), builds the adapter from that
folder, loads the backbone's own transformers processor from the same folder (its
tokenizer and image processor checked against the folder's files, so class defaults cannot
stand in), and calls it with the adapter's ``reference_prompt``. Clause 17 compares what
``prepare`` gives with the processor's output. Clause 20 runs the model's own forward on
the processor's output and compares what reaches the language model and the vision
modules (a forward pre-hook with kwargs at each boundary) with what the adapter's forward
passes: position ids as the model computes them for the unpadded sample, attention masks
(value and form), image inputs and grid sizes, the embeddings, and the last hidden state.
"""

from __future__ import annotations

import contextlib
import dataclasses
import inspect
import json
import os
from typing import Any

import torch
from hypothesis import given, note
from torch import nn

from wamcore.adapter import BackboneAdapter, CanonicalBatch, ReferencePrompt
from wamcore.contract.clauses._base import (
    ContractSubject,
    _call,
    _drawn_one,
    _forward,
    _max_diff,
    _settings,
    _violate,
)
from wamcore.contract.strategies import BatchRecipe, batch_recipes
from wamcore.specs import BackboneSpec

DOC = "docs/writing-an-adapter.md, section 'The reference for your inputs'"


# --------------------------------------------------------------------------- the reference rig


@dataclasses.dataclass
class ReferenceRig:
    adapter: BackboneAdapter
    processor: Any
    folder: str


def _norm(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return [_norm(x) for x in v]
    if isinstance(v, dict):
        return {k: _norm(x) for k, x in v.items()}
    if hasattr(v, "items") and callable(v.items):  # SizeDict and friends
        return {k: _norm(x) for k, x in v.items() if x is not None}
    if isinstance(v, float):
        return round(v, 7)
    return v


#: preprocessor_config.json keys that name things rather than set values
_NAME_KEYS = {"image_processor_type", "processor_class", "auto_map", "_processor_class", "backend"}


def _check_processor_from_folder(key: str, processor: Any, folder: str) -> None:
    """The reference's image processor and tokenizer are the folder's, and the folder's
    preprocessing is not the image processor class's defaults."""
    from transformers import AutoTokenizer

    ip = getattr(processor, "image_processor", None)
    path = os.path.join(folder, "preprocessor_config.json")
    if ip is not None and os.path.isfile(path):
        with open(path) as f:
            saved = json.load(f)
        for k, want in saved.items():
            if k in _NAME_KEYS or not hasattr(ip, k):
                continue
            got = getattr(ip, k)
            if _norm(got) != _norm(want) and not (isinstance(got, dict) or hasattr(got, "items")):
                raise _violate(key, f"the reference processor's image processor has {k}={got!r} where the "
                               f"checkpoint's preprocessor_config.json says {want!r}: reference_processor() must "
                               "load it from the checkpoint folder's files, never build it from class defaults "
                               f"({DOC})")
        try:
            default = type(ip)()
        except Exception:  # a class that needs arguments has no defaults to coincide with
            default = None
        fields = [k for k in ("image_mean", "image_std") if k in saved and hasattr(default, k)]
        if default is not None and fields and all(_norm(getattr(default, k)) == _norm(saved[k]) for k in fields):
            raise _violate(key, f"the tiny checkpoint's {' and '.join(fields)} equal the class defaults of "
                           f"{type(ip).__name__} ({[saved[k] for k in fields]}): give the tiny preset's image "
                           "processor non-default values (say a mean and std that differ per channel), so that a "
                           "processor built from class defaults cannot match the checkpoint by coincidence")
    tok = getattr(processor, "tokenizer", None)
    if tok is not None:
        own = AutoTokenizer.from_pretrained(folder)
        if tok.get_vocab() != own.get_vocab() or tok.all_special_tokens != own.all_special_tokens:
            raise _violate(key, "the reference processor's tokenizer is not the checkpoint folder's (another "
                           f"vocabulary or other special tokens): load it from the folder's files ({DOC})")


def _no_reference(subject: ContractSubject) -> str | None:
    reason = getattr(subject.adapter_cls, "no_reference", None)
    return str(reason) if reason else None


def reference_rig(subject: ContractSubject, key: str) -> ReferenceRig:
    """The adapter built from the tiny checkpoint and the backbone's own processor loaded
    from it (cached on the subject)."""
    if "rig" in subject._extra:
        return subject._extra["rig"]
    cls = subject.adapter_cls
    try:
        folder = subject.checkpoint()
    except NotImplementedError as exc:
        raise _violate(key, f"{cls.__name__}.save_tiny_checkpoint is not implemented; the reference is loaded from "
                       "the tiny checkpoint's files (docs/writing-an-adapter.md, section 'save_tiny_checkpoint')") \
            from exc
    except Exception as exc:
        raise _violate(key, f"save_tiny_checkpoint raised {type(exc).__name__}: {exc}") from exc
    spec = BackboneSpec(adapter=cls.name, model=folder, seed=subject.seed + subject.CHECKPOINT_SEED_OFFSET)
    adapter = _call("building the adapter from the tiny checkpoint (backbone.model)", subject.construct, spec,
                    "building the adapter from the tiny checkpoint (backbone.model)").eval()
    probe = BatchRecipe(("open",), ("main",), 32, 32, 0, None).build()
    prompt = _call("reference_prompt()", adapter.reference_prompt, probe)
    if prompt is None:
        legacy = " (reference_inputs() is no longer read: the suite builds the reference itself)" \
            if hasattr(type(adapter), "reference_inputs") else ""
        raise _violate(key, f"{cls.__name__}.reference_prompt() is not implemented{legacy}: return the "
                       "prompt text and images for the backbone's own transformers processor (a ReferencePrompt), "
                       "or, where no such processor exists, set the class attribute no_reference to the reason "
                       f"({DOC})")
    if not isinstance(prompt, ReferencePrompt):
        raise _violate(key, f"reference_prompt() returned {type(prompt).__name__}, expected a ReferencePrompt")
    processor = _call("reference_processor(folder)", adapter.reference_processor, folder)
    _check_processor_from_folder(key, processor, folder)
    tok = processor.tokenizer
    from transformers import AddedToken

    tok.add_tokens([AddedToken(t, special=True, normalized=False)
                    for t in (adapter.latent_action_token, adapter.flow_token)], special_tokens=True)
    ids = (tok.convert_tokens_to_ids(adapter.latent_action_token), tok.convert_tokens_to_ids(adapter.flow_token))
    if ids != (adapter.latent_action_token_id, adapter.flow_token_id):
        raise _violate(key, f"the placeholders get ids {ids} when added to the checkpoint's own tokenizer, but the "
                       f"adapter uses {(adapter.latent_action_token_id, adapter.flow_token_id)}: register them the "
                       "way the tokenizer would (added special tokens after the vocabulary)")
    tok.padding_side = "left"
    rig = ReferenceRig(adapter, processor, folder)
    subject._extra["rig"] = rig
    return rig


def run_processor(rig: ReferenceRig, key: str, batch: CanonicalBatch) -> dict[str, torch.Tensor]:
    """The backbone's own processor on the adapter's reference prompt for ``batch``."""
    from transformers.utils import logging as hf_logging

    prompt = _call("reference_prompt()", rig.adapter.reference_prompt, batch)
    _check_prompt_is_the_batch(key, rig.adapter, batch, prompt, rig.processor)
    verbosity = hf_logging.get_verbosity()
    hf_logging.set_verbosity_error()
    try:
        out = rig.processor(text=prompt.text, images=prompt.images, padding=True, return_tensors="pt",
                            **prompt.kwargs)
    except Exception as exc:
        raise _violate(key, f"the backbone's own processor ({type(rig.processor).__name__}, loaded from the "
                       f"checkpoint) raised {type(exc).__name__}: {exc} on the adapter's reference_prompt()") from exc
    finally:
        hf_logging.set_verbosity(verbosity)
    return {k: v for k, v in out.items() if isinstance(v, torch.Tensor)}


def _flat_images(images: Any) -> list[Any]:
    out: list[Any] = []
    for x in images:
        if isinstance(x, (list, tuple)):
            out += _flat_images(x)
        else:
            out.append(x)
    return out


def _chat_template(processor: Any) -> tuple[Any, str] | None:
    """The checkpoint's chat template and what renders it (the processor's own, else its
    tokenizer's), or None where the checkpoint has none."""
    for owner in (processor, getattr(processor, "tokenizer", None)):
        template = getattr(owner, "chat_template", None)
        if isinstance(template, str) and template and hasattr(owner, "apply_chat_template"):
            return owner, template
    return None


def _check_chat_template(key: str, adapter: BackboneAdapter, batch: CanonicalBatch, prompt: ReferencePrompt,
                         processor: Any) -> bool:
    """Where the checkpoint has a chat template, each reference text is that template's
    rendering of one user turn (the sample's images, then its instruction) with the
    generation prompt, then the query placeholders: the prompt comes from the checkpoint's
    files, not from the adapter."""
    from wamcore.adapter import images_for_sample

    found = _chat_template(processor)
    if found is None:
        return False
    owner, _ = found
    for i, (text, instruction) in enumerate(zip(prompt.text, batch.instructions)):
        n = len(images_for_sample(batch, i, adapter.supported_views))
        messages = [{"role": "user", "content": [*({"type": "image"} for _ in range(n)),
                                                 {"type": "text", "text": instruction}]}]
        try:
            want = owner.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
        except Exception as exc:
            raise _violate(key, f"the checkpoint's chat template does not render a user turn of {n} image(s) and "
                           f"text: {type(exc).__name__}: {exc}") from exc
        if not text.startswith(want):
            at = next((k for k, (a, b) in enumerate(zip(text, want)) if a != b), min(len(text), len(want)))
            raise _violate(key, f"reference_prompt()'s text for sample {i} is not the checkpoint's chat template "
                           f"rendered for its images and instruction (they part at character {at}: "
                           f"{text[max(0, at - 12): at + 12]!r} where the template gives "
                           f"{want[max(0, at - 12): at + 12]!r}): the prompt left out or rewrote the chat markup "
                           "(roles, turn markers, the generation prompt), in prepare() and reference_prompt() alike "
                           f"({DOC})")
    return True


def _check_prompt_is_the_batch(key: str, adapter: BackboneAdapter, batch: CanonicalBatch,
                               prompt: ReferencePrompt, processor: Any = None) -> None:
    """The reference is the canonical batch itself, not the adapter's reading of it: its
    images are the batch's views bitwise (present views, in ``supported_views`` order, at
    their own sizes), each text holds its instruction verbatim, and ends with the query
    placeholders in the layout's order. A change made in a helper that ``prepare`` and
    ``reference_prompt`` share (views resized to a square before tiling, stop words dropped)
    would otherwise agree with itself."""
    import numpy as np

    from wamcore.adapter import images_for_sample

    want = [(i, v, img) for i in range(batch.batch_size) for v, img in images_for_sample(batch, i,
                                                                                       adapter.supported_views)]
    got = _flat_images(prompt.images)
    if len(got) != len(want):
        raise _violate(key, f"reference_prompt() passes {len(got)} image(s) for a batch with {len(want)} present "
                       f"view(s): the reference must be the batch's own views ({DOC})")
    for (i, v, img), g in zip(want, got):
        arr = np.asarray(g)
        ref = img.detach().cpu().numpy()
        if arr.shape != ref.shape or arr.dtype != ref.dtype or not np.array_equal(arr, ref):
            raise _violate(key, f"reference_prompt()'s image for sample {i}, view {v!r} is not the batch's image "
                           f"(shape {arr.shape} {arr.dtype}, the batch's {ref.shape} {ref.dtype}"
                           f"{'' if arr.shape != ref.shape else ', other pixels'}): the reference must get the "
                           "canonical views untouched, so a resize, crop or colour change made before both prepare() "
                           f"and reference_prompt() is seen ({DOC})")
    if len(prompt.text) != batch.batch_size:
        raise _violate(key, f"reference_prompt() gives {len(prompt.text)} texts for a batch of {batch.batch_size}")
    la, fl = adapter.latent_action_token, adapter.flow_token
    n_la, n_fl = adapter.layout.num_latent_action, adapter.layout.num_flow
    queries = la * n_la + fl * n_fl if adapter.layout.order == "latent_action_first" else fl * n_fl + la * n_la
    for i, (text, instruction) in enumerate(zip(prompt.text, batch.instructions)):
        if instruction not in text:
            raise _violate(key, f"reference_prompt()'s text for sample {i} does not contain its instruction "
                           f"{instruction!r} verbatim: the reference must read the caller's instruction, so text "
                           f"dropped or rewritten before both prepare() and reference_prompt() is seen ({DOC})")
        if not text.endswith(queries):
            raise _violate(key, f"reference_prompt()'s text for sample {i} does not end with the query placeholders "
                           f"in the layout's order ({n_la} x {la}, {n_fl} x {fl}, {adapter.layout.order})")
    if processor is not None:
        _check_chat_template(key, adapter, batch, prompt, processor)


def _within_limit(adapter: BackboneAdapter, text: str) -> str:
    """``text`` less its last words until the adapter's tokenizer (if it has one) gives at most
    ``max_instruction_tokens`` tokens: the backbone's own processor does not cut instructions."""
    tok = getattr(adapter, "tokenizer", None)
    if tok is None:
        return text
    words = text.split(" ")
    count = lambda t: len(tok(t, add_special_tokens=False, split_special_tokens=True)["input_ids"])  # noqa: E731
    while len(words) > 1 and count(" ".join(words)) > adapter.spec.max_instruction_tokens:
        words.pop()
    return " ".join(words)


def _limited(adapter: BackboneAdapter, recipe: BatchRecipe) -> BatchRecipe:
    from dataclasses import replace

    return replace(recipe, instructions=tuple(_within_limit(adapter, t) for t in recipe.instructions))


def _draw_recipe(views: tuple[str, ...]):
    """Every view, each of its own size and aspect ratio, compared per view."""
    return batch_recipes(views, max_batch=2, words_only=True, views_differ=True)


# --------------------------------------------------------------------------- clause 17


def _prepared_value(prepared, key: str):
    if key == "input_ids":
        return prepared.input_ids
    if key == "attention_mask":
        return prepared.attention_mask
    return prepared.model_kwargs.get(key)


def _compare(key: str, name: str, got: torch.Tensor, want: torch.Tensor, where: str, hint: str) -> None:
    got, want = torch.as_tensor(got).detach().cpu(), torch.as_tensor(want).detach().cpu()
    if tuple(got.shape) != tuple(want.shape):
        raise _violate(key, f"{name} has shape {tuple(got.shape)} where {where} gives {tuple(want.shape)}: {hint}")
    if torch.is_floating_point(want) or torch.is_floating_point(got):
        d = _max_diff(got, want)
        if d > 1e-4 * (1.0 + float(want.float().abs().max()) if want.numel() else 1.0):
            raise _violate(key, f"{name} differs from what {where} gives (max abs diff {d:.3g}): {hint}")
    elif not torch.equal(got.long(), want.long()):
        raise _violate(key, f"{name} differs from what {where} gives ({int((got.long() != want.long()).sum())} "
                       f"entries differ): {hint}")


def _sizes(recipe: BatchRecipe) -> str:
    return ", ".join(f"{v} {h}x{w}" for v in recipe.views for h, w in [recipe.size_of(v)])


def check_reference_inputs(subject: ContractSubject, examples: int) -> dict[str, Any]:
    reason = _no_reference(subject)
    if reason:
        return {"reference": f"none: {reason}"}
    rig = reference_rig(subject, "reference_inputs")
    adapter = rig.adapter
    compared: set[str] = set()

    @_settings(examples)
    @given(recipe=_draw_recipe(adapter.supported_views))
    def prop(recipe: BatchRecipe) -> None:
        _drawn_one()
        recipe = _limited(adapter, recipe)
        note(repr(recipe))
        batch = recipe.build()
        prepared = _call("prepare()", adapter.prepare, batch)
        ref = run_processor(rig, "reference_inputs", batch)
        where = f"the backbone's own processor (loaded from the checkpoint) for images {_sizes(recipe)}"
        for name, want in ref.items():
            got = _prepared_value(prepared, name)
            if got is None:
                continue  # what the model makes of a missing argument is clause 20's question
            hint = {
                "input_ids": "another prompt (a missing or extra separator, BOS or image marker), image tokens "
                             "counted from a square, transposed or shared grid, or resizing that ignores a view's "
                             "own aspect ratio",
                "attention_mask": "padding on the other side, or padding marked as real",
            }.get(name, "another normalisation (mean/std not read from the checkpoint), channel order, resampling, "
                        "patch order, a view resized to another view's size, or a transposed grid")
            _compare("reference_inputs", name, got, want, where, hint)
            compared.add(name)

    prop()
    return {"reference": "checkpoint processor", "compared": ",".join(sorted(compared)),
            "chat_template": "checkpoint's" if _chat_template(rig.processor) is not None else "none"}


# --------------------------------------------------------------------------- clause 20


def language_model(adapter: BackboneAdapter) -> tuple[str, nn.Module]:
    """The module that owns ``language_layers()`` (the text model whose forward takes
    ``inputs_embeds``)."""
    layers = adapter.language_layers()
    for name, module in adapter.backbone.named_modules():
        if any(child is layers for child in module.children()):
            return name, module
    raise RuntimeError("no module of the backbone owns language_layers()")


@dataclasses.dataclass
class Capture:
    """Arguments seen at the model's forward boundaries during one forward."""

    calls: dict[str, list[tuple[tuple, dict]]] = dataclasses.field(default_factory=dict)
    positions: list[torch.Tensor] = dataclasses.field(default_factory=list)


def _detached(x: Any) -> Any:
    if isinstance(x, torch.Tensor):
        return x.detach().clone()
    if isinstance(x, (list, tuple)):
        return type(x)(_detached(v) for v in x)
    if isinstance(x, dict):
        return {k: _detached(v) for k, v in x.items()}
    return x


@contextlib.contextmanager
def capture_boundaries(adapter: BackboneAdapter, queries: torch.Tensor | None = None):
    """Pre-hooks (with kwargs) on the language model, on every other top-level part of the
    backbone (the vision tower, the merger or connector) and on the rotary embedding. With
    ``queries``, the language model's ``inputs_embeds`` get them at the last positions first
    (the reference path embeds placeholder ids; the adapter puts its queries there)."""
    lm_name, lm = language_model(adapter)
    cap = Capture()
    parts = {lm_name: lm}
    for name, child in adapter.backbone.named_children():
        if child is not lm and not any(child is m for m in lm.modules()) and any(True for _ in child.parameters()):
            if not any(lm is m for m in child.modules()):
                parts[name] = child
    handles = []

    def substitute(module, args, kwargs):
        emb = kwargs.get("inputs_embeds")
        if emb is None:
            return None
        n = queries.shape[0]
        emb = torch.cat([emb[:, :-n], queries.to(emb.dtype).unsqueeze(0).expand(emb.shape[0], -1, -1)], dim=1)
        return args, {**kwargs, "inputs_embeds": emb}

    def recorder(name):
        def hook(module, args, kwargs):
            cap.calls.setdefault(name, []).append((_detached(args), _detached(kwargs)))
        return hook

    def rotary(module, args, kwargs):
        pos = kwargs.get("position_ids", args[1] if len(args) > 1 else None)
        if isinstance(pos, torch.Tensor):
            cap.positions.append(pos.detach().clone())

    try:
        if queries is not None:
            handles.append(lm.register_forward_pre_hook(substitute, with_kwargs=True))
        for name, module in parts.items():
            handles.append(module.register_forward_pre_hook(recorder(name), with_kwargs=True))
        rot = [m for m in lm.modules() if "rotary" in type(m).__name__.lower()]
        if rot:
            handles.append(rot[0].register_forward_pre_hook(rotary, with_kwargs=True))
        cap.lm_name = lm_name  # type: ignore[attr-defined]
        yield cap
    finally:
        for h in handles:
            h.remove()


def model_forward(adapter: BackboneAdapter, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
    """The backbone's own forward on a processor's output (every argument it accepts)."""
    accepted = inspect.signature(adapter.backbone.forward).parameters
    dtype = next(adapter.backbone.parameters()).dtype
    device = next(adapter.backbone.parameters()).device
    kwargs = {}
    for k, v in inputs.items():
        if k in accepted and k != "labels":
            kwargs[k] = v.to(device, dtype) if torch.is_floating_point(v) else v.to(device)
    with torch.no_grad():
        out = adapter.backbone(**kwargs, use_cache=False)
    return out.last_hidden_state


def _flat(x: Any, prefix: str) -> dict[str, Any]:
    """Tensors (and None) inside nested lists, tuples and dicts, by path."""
    if isinstance(x, (list, tuple)):
        out: dict[str, Any] = {}
        for i, v in enumerate(x):
            out.update(_flat(v, f"{prefix}[{i}]"))
        return out
    if isinstance(x, dict):
        out = {}
        for k, v in x.items():
            out.update(_flat(v, f"{prefix}[{k!r}]"))
        return out
    if x is None or isinstance(x, torch.Tensor):
        return {prefix: x}
    return {}


def _form(x: Any) -> str:
    if x is None:
        return "None"
    if isinstance(x, torch.Tensor):
        return f"a {x.ndim}-D {str(x.dtype).replace('torch.', '')} tensor of shape {tuple(x.shape)}"
    if isinstance(x, dict):
        return f"a dict of masks {sorted(x)}"
    return type(x).__name__


#: language-model arguments compared per sample (positions) or not at all (caches, flags)
_LM_SKIP = {"position_ids", "cache_position", "past_key_values", "use_cache", "input_ids", "return_dict",
            "output_attentions", "output_hidden_states"}


def _real(mask: torch.Tensor, i: int) -> torch.Tensor:
    return mask[i].bool().nonzero().flatten()


def check_model_inputs(subject: ContractSubject, examples: int) -> dict[str, Any]:
    reason = _no_reference(subject)
    if reason:
        return {"reference": f"none: {reason}"}
    key = "model_inputs"
    rig = reference_rig(subject, key)
    adapter = rig.adapter
    seen: set[str] = set()

    @_settings(examples)
    @given(recipe=_draw_recipe(adapter.supported_views))
    def prop(recipe: BatchRecipe) -> None:
        _drawn_one()
        recipe = _limited(adapter, recipe)
        note(repr(recipe))
        batch = recipe.build()
        prepared = _call("prepare()", adapter.prepare, batch)
        queries = adapter.query_embeddings().detach()
        with capture_boundaries(adapter) as mine:
            out = _forward(adapter, batch)
        ref = run_processor(rig, key, batch)
        if "input_ids" in ref and not torch.equal(ref["input_ids"].cpu(), prepared.input_ids.cpu()):
            raise _violate(key, "the backbone's own processor gives other input_ids than prepare() (clause 17 says "
                           "how), so the model cannot be given the same inputs")
        with capture_boundaries(adapter, queries) as theirs:
            model_forward(adapter, ref)
        where = "the model's own forward on its processor's output"
        # the vision side: every part the reference path runs, with the same inputs
        for part, calls in theirs.calls.items():
            if part == mine.lm_name:
                continue
            got = mine.calls.get(part, [])
            if len(got) != len(calls):
                raise _violate(key, f"backbone.{part} runs {len(got)} time(s) in the adapter's forward and "
                               f"{len(calls)} time(s) in {where}: the adapter calls another submodule, or skips one")
            for (a_args, a_kw), (r_args, r_kw) in zip(got, calls):
                mine_t = {**_flat(list(a_args), "args"), **_flat(a_kw, "")}
                ref_t = {**_flat(list(r_args), "args"), **_flat(r_kw, "")}
                for name, want in ref_t.items():
                    have = mine_t.get(name)
                    if (want is None) != (have is None):
                        raise _violate(key, f"backbone.{part} receives {name} as {_form(have)} where {where} "
                                       f"passes {_form(want)}")
                    if want is not None:
                        _compare(key, f"backbone.{part}'s {name.strip('[]')}", have, want, where,
                                 "pixel values or grid sizes not the processor's (per view: a view resized to "
                                 "another's size, a transposed grid)")
                    seen.add(f"{part}:{name}")
        # the language model: masks (value and form), embeddings at real positions, everything else it gets
        (_, lm_mine), = mine.calls[mine.lm_name][:1] or [((), {})]
        (_, lm_ref), = theirs.calls[theirs.lm_name][:1] or [((), {})]
        mask = prepared.attention_mask.cpu()
        for name in sorted(set(lm_mine) | set(lm_ref)):
            if name in _LM_SKIP:
                continue
            have, want = lm_mine.get(name), lm_ref.get(name)
            if name == "inputs_embeds" and have is not None and want is not None:
                for i in range(mask.shape[0]):
                    r = _real(mask, i)
                    _compare(key, f"inputs_embeds of sample {i} at its real positions", have[i, r], want[i, r], where,
                             "image features scattered elsewhere, or the model re-embeds other ids")
                seen.add("lm:inputs_embeds")
                continue
            fh, fw = _flat(have, name), _flat(want, name)
            def other_form(a: Any, b: Any) -> bool:
                if (a is None) != (b is None):
                    return True
                return a is not None and (a.ndim != b.ndim or torch.is_floating_point(a) != torch.is_floating_point(b))

            if sorted(fh) != sorted(fw) or any(other_form(fh[k], fw[k]) for k in fh):
                raise _violate(key, f"the language model receives {name} as {_form(have)} where {where} passes "
                               f"{_form(want)}: "
                               + ("a mask in a form some layers ignore (a 4-D or float mask hides the padding from "
                                  "recurrent and linear-attention layers, which read only the 2-D padding mask), or "
                                  "a missing input the model builds the mask from (token_type_ids for prefix-LM "
                                  "attention over image and prompt)" if "mask" in name else
                                  "an argument the adapter does not pass (or passes unasked)"))
            for k in fh:
                if fw[k] is not None:
                    _compare(key, f"the language model's {k}", fh[k], fw[k], where,
                             "another attention mask (token types, prefix-LM attention, padding)" if "mask" in name
                             else "an input the model computes otherwise")
            seen.add(f"lm:{name}")
        # per sample, unpadded: positions as the model counts them, and the last hidden state
        hidden = out.backbone_hidden
        for i in range(batch.batch_size):
            one = run_processor(rig, key, batch.select([i]))
            with capture_boundaries(adapter, queries) as alone:
                h_ref = model_forward(adapter, one)
            r = _real(mask, i)
            if mine.positions and alone.positions:
                got, want = mine.positions[0], alone.positions[0]
                got_i = got.expand(*got.shape[:-2], mask.shape[0], got.shape[-1])[..., i, :][..., r]
                want_i = want[..., 0, :]
                if got_i.shape != want_i.shape or not torch.equal(got_i.long().cpu(), want_i.long().cpu()):
                    first = [int(v) for v in got_i.reshape(-1, got_i.shape[-1])[0, :4]]
                    ref_first = [int(v) for v in want_i.reshape(-1, want_i.shape[-1])[0, :4]]
                    offset = (got_i.long().cpu() - want_i.long().cpu()).unique() if got_i.shape == want_i.shape \
                        else torch.tensor([])
                    one_d = got_i.ndim == 1 or (got_i.ndim == 2 and got_i.shape[0] == 1)
                    note_1d = (f" On this 1-D RoPE model a constant offset ({int(offset[0]):+d}) changes no output "
                               "(rotary attention sees only differences), which is why the other clauses pass; pass "
                               "the positions the model computes all the same (an offset does change absolute "
                               "position tables, caches and longer prompts)") if one_d and offset.numel() == 1 else ""
                    raise _violate(key, f"position ids of sample {i} at its real tokens (first {first}) differ from "
                                   f"the model's own for the unpadded sample (first {ref_first}): positions dropped "
                                   "(M-RoPE falls back to 1-D positions without the image grid), counted from the "
                                   "padded start, from 0 where the model counts from 1, or not passed at all."
                                   + note_1d)
                seen.add("positions")
            if hidden is not None:
                _compare(key, f"the last hidden state of sample {i} at its real positions", hidden[i, r],
                         h_ref[0], "the model's own forward on the unpadded sample",
                         "the model is called with other inputs (masks, positions, token types) or through "
                         "another submodule")
                seen.add("hidden")

    prop()
    return {"reference": "checkpoint processor + model forward", "compared": ",".join(sorted(seen))}
