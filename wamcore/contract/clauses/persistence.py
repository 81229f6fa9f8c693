"""Clauses 6 and 16: save and reload, the from_pretrained and weights='random' paths."""

from __future__ import annotations

import os
import tempfile
from typing import Any

import torch

from wamcore.adapter import BackboneAdapter
from wamcore.contract.clauses._base import (
    ContractSubject,
    _call,
    _forward,
    _max_diff,
    _repeatable,
    _same_seed_same_adapter,
    _violate,
    _wrap,
)
from wamcore.contract.strategies import BatchRecipe
from wamcore.specs import BackboneSpec


def check_save_reload(subject: ContractSubject, examples: int) -> dict[str, Any]:
    from safetensors.torch import load_model, save_model

    adapter = subject.build()
    recipe = BatchRecipe(("place the cream cheese in the bowl", "🍅 → basket"), adapter.supported_views, 24, 36, 11,
                         (True, False) if "wrist" in adapter.supported_views else None)
    batch = recipe.build()
    ref = _repeatable(adapter, batch, "save_reload")
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "adapter.safetensors")
        save_model(adapter, path)
        twin = _call("building a second adapter", subject.build, fresh=True)
        _same_seed_same_adapter(adapter, twin, "save_reload")
        del twin
        other = _call("building a second adapter", subject.build, seed=subject.seed + 1000, fresh=True)
        try:
            missing, unexpected = load_model(other, path, strict=True)
        except RuntimeError as exc:
            raise _violate("save_reload", f"state dict does not load strictly into a fresh adapter: {exc}") from exc
        if missing or unexpected:
            raise _violate("save_reload", f"missing keys {missing}, unexpected keys {unexpected}")
        other.eval()
        out = _forward(other, batch)
    for name in ("tokens", "latent_action_states", "flow_states"):
        if not torch.equal(getattr(out, name), getattr(ref, name)):
            diff = float((getattr(out, name).float() - getattr(ref, name).float()).abs().max())
            raise _violate("save_reload", f"{name} differ after save and reload (max abs diff {diff:.3g}): state "
                           "kept outside the state dict (a plain tensor attribute, a buffer with persistent=False), "
                           "or something built from an unseeded or unordered source (tokenizer ids that change "
                           "between builds)")
    _save_reload_after_training(subject, batch)
    return {}


def _save_reload_after_training(subject: ContractSubject, batch) -> None:
    """A few training steps, then save and reload: the eval outputs are identical (state
    that training changes must be in the state dict, and be read back the same way)."""
    from safetensors.torch import load_model, save_model

    trained = _call("building the adapter", subject.build, fresh=True, seed=subject.seed + 2000)
    opt = torch.optim.Adam([p for p in trained.parameters() if p.requires_grad], lr=1e-2)
    trained.train()
    try:
        for _ in range(3):
            out = _call("the adapter's forward in train mode", trained, batch)
            loss = out.latent_action_states.float().pow(2).mean() + out.flow_states.float().pow(2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    finally:
        trained.eval()
    ref = _forward(trained, batch)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "trained.safetensors")
        save_model(trained, path)
        other = _call("building a second adapter", subject.build, seed=subject.seed + 3000, fresh=True)
        load_model(other, path, strict=True)
        other.eval()
        out = _forward(other, batch)
    for name in ("tokens", "latent_action_states", "flow_states"):
        d = _max_diff(getattr(out, name), getattr(ref, name))
        if d > 0.0:
            raise _violate("save_reload", f"after 3 training steps, {name} differ by {d:.3g} between the trained "
                           "adapter and a fresh one that loaded its saved state dict: state that training changes is "
                           "kept outside the state dict (a buffer with persistent=False, a running statistic in a "
                           "plain attribute) or recomputed differently on load")


def _backbone_state(adapter: BackboneAdapter) -> dict[str, torch.Tensor]:
    return {k: v for k, v in adapter.backbone.state_dict().items() if torch.is_floating_point(v)}


def check_pretrained(subject: ContractSubject, examples: int) -> dict[str, Any]:
    cls = subject.adapter_cls
    seed = subject.seed + 3
    views = cls.supported_views
    batch = BatchRecipe(("place the cream cheese in the bowl", "open"), views, 30, 44, 13,
                        (False, True) if "wrist" in views else None).build()
    with tempfile.TemporaryDirectory() as tmp:
        folder = os.path.join(tmp, "tiny-checkpoint")
        try:
            cls.save_tiny_checkpoint(folder, hidden_size=32, seed=seed)
        except NotImplementedError as exc:
            raise _violate("pretrained", f"{cls.__name__}.save_tiny_checkpoint is not implemented (a hook added "
                           "after the 9-clause suite; TransformersAdapter has a default): write the tiny preset with "
                           "the model class's own save_pretrained (plus tokenizer and processor files) so the "
                           "from_pretrained path can be tested (docs/writing-an-adapter.md, section "
                           "'save_tiny_checkpoint'; CHANGELOG.md)") from exc
        except Exception as exc:
            raise _wrap(exc, "save_tiny_checkpoint") from exc
        files = os.listdir(folder) if os.path.isdir(folder) else []
        if "config.json" not in files or not any(f.endswith(".safetensors") for f in files):
            raise _violate("pretrained", f"save_tiny_checkpoint wrote {sorted(files)}: expected config.json and "
                           "safetensors weights (save_pretrained(..., safe_serialization=True))")
        pickled = [f for f in files if f.endswith((".bin", ".pt", ".pth", ".pkl"))]
        if pickled:
            raise _violate("pretrained", f"save_tiny_checkpoint wrote pickle files {pickled}")
        spec = BackboneSpec(adapter=cls.name, model=folder, seed=seed)
        loaded = _call("building the adapter from the saved folder (backbone.model)", subject.construct, spec,
                       "building the adapter from the saved folder (backbone.model)").eval()
        preset = _call("building the tiny preset", subject.build, hidden_size=32, seed=seed)
        ref = _repeatable(preset, batch, "pretrained")
        out = _forward(loaded, batch)
        for name in ("tokens", "latent_action_states", "flow_states", "attention_mask"):
            d = _max_diff(getattr(out, name), getattr(ref, name))
            if d > 0.0:
                raise _violate("pretrained", f"{name} differ by {d:.3g} between the saved tiny checkpoint loaded "
                               "through backbone.model and the tiny preset with the same seed: the pretrained path "
                               "builds another tokenizer or image processor (its config not read from the folder), "
                               "loads into another class, save_tiny_checkpoint does not save the preset's weights, or "
                               "the tiny weights are not drawn from spec.seed")
        # weights: random builds the folder's architecture with fresh, seeded weights
        rnd_spec = BackboneSpec(adapter=cls.name, model=folder, weights="random", seed=seed + 7)
        try:
            rnd = subject.construct(rnd_spec, "building the adapter with weights='random'").eval()
        except NotImplementedError as exc:
            raise _violate("pretrained", "backbone.weights='random' is not implemented: build the architecture from "
                           "the folder's config with weights drawn from spec.seed (benchmarks and parameter "
                           "accounting use it)") from exc
        except Exception as exc:
            raise _wrap(exc, "building the adapter with weights='random'") from exc
        rs, ls = _backbone_state(rnd), _backbone_state(loaded)
        shapes_r = {k: tuple(v.shape) for k, v in rs.items()}
        shapes_l = {k: tuple(v.shape) for k, v in ls.items()}
        if sorted(shapes_r) != sorted(shapes_l) or any(
                shapes_r[k] != shapes_l[k] for k in shapes_r if not k.endswith("embed_tokens.weight")):
            raise _violate("pretrained", "weights='random' builds another architecture than the checkpoint's config")
        if all(torch.equal(rs[k], ls[k]) for k in rs if rs[k].shape == ls[k].shape and rs[k].numel() > 1
               and not bool((ls[k] == ls[k].flatten()[0]).all())):
            raise _violate("pretrained", "weights='random' loaded the checkpoint's weights (the flag is ignored)")
        _forward(rnd, batch)
        again = _call("building the adapter with weights='random' again", subject.construct, rnd_spec,
                      "building the adapter with weights='random' again")
        if any(not torch.equal(v, _backbone_state(again)[k]) for k, v in rs.items()):
            raise _violate("pretrained", "two weights='random' builds with the same spec.seed differ: draw the "
                           "weights from spec.seed (torch.random.fork_rng + manual_seed)")
        # weights: supplied builds the folder's architecture and loads none of its weights (an
        # export supplies every tensor); with the checkpoint's tensors it is the loaded adapter
        try:
            sup = subject.construct(BackboneSpec(adapter=cls.name, model=folder, weights="supplied", seed=seed + 11),
                                    "building the adapter with weights='supplied'").eval()
        except NotImplementedError as exc:
            raise _violate("pretrained", "backbone.weights='supplied' is not implemented: build the architecture "
                           "from the folder's config, with its tokenizer and processor, and load no weights (an export "
                           "or checkpoint loads every tensor)") from exc
        except Exception as exc:
            raise _wrap(exc, "building the adapter with weights='supplied'") from exc
        full = loaded.state_dict()
        if sorted(sup.state_dict()) != sorted(full) or any(
                tuple(v.shape) != tuple(full[k].shape) for k, v in sup.state_dict().items()):
            raise _violate("pretrained", "weights='supplied' builds another architecture than the checkpoint's config")
        ss = _backbone_state(sup)
        if all(torch.equal(ss[k], ls[k]) for k in ss if ss[k].shape == ls[k].shape and ss[k].numel() > 1
               and not bool((ls[k] == ls[k].flatten()[0]).all())):
            raise _violate("pretrained", "weights='supplied' loaded the checkpoint's weights: build from the config "
                           "alone (the caller supplies every tensor)")
        sup.load_state_dict(full)
        d = max(_max_diff(getattr(_forward(sup, batch), n), getattr(out, n)) for n in ("tokens", "flow_states"))
        if d > 0.0:
            raise _violate("pretrained", f"weights='supplied' with the checkpoint's tensors differs from the loaded "
                           f"adapter by {d:.3g}: it builds another tokenizer or processor than the folder's")
    return {}
