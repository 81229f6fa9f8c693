"""Which state-dict entries the inference graph reads, found by running it.

Two recorders watch ``policy.predict`` on a set of probe inputs:

- a ``TorchDispatchMode`` sees every tensor that enters an ATen op (after autograd and
  ``torch.nn.functional`` have been unwrapped, so views, dtype casts, fused kernels and
  ``.item()`` all count). A state-dict key is *read* when the storage of its tensor enters
  any op. Matching by storage is conservative: keys that share a storage are read together.
- forward hooks on every module record the *paths* of the modules that are called, so the
  export can tell which registration of a doubly registered module the graph went through
  (that one keeps the tensor, the other is an alias), and which modules can be left out
  of the inference build altogether.

The probes cover every optional input the canonical batch admits (each optional view
absent, present, and present but masked for some samples; batch sizes 1 and 2; the fast
and the reference integration path). A branch that depends on data no probe exercises is
not seen: see docs/export.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable

import torch
from torch import nn
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves

from wamcore.adapter import MAIN_VIEW, CanonicalBatch

RETAINED = "retained"
TRAINING_ONLY = "training_only"
ALIAS = "alias"

PROBE_INSTRUCTIONS = ("pick up the red block", "open the top drawer of the cabinet and put the black bowl inside it")


@dataclass
class Probe:
    name: str
    obs: CanonicalBatch
    state: torch.Tensor | None
    noise: torch.Tensor
    fast: bool


def storage_id(t: torch.Tensor) -> tuple[str, int]:
    """Identity of a tensor's memory (device and base address of its storage)."""
    return (str(t.device), t.untyped_storage().data_ptr())


def view_id(t: torch.Tensor) -> tuple:
    """Identity of the exact view: same memory, offset, shape, stride and dtype."""
    return (*storage_id(t), t.storage_offset(), tuple(t.shape), tuple(t.stride()), t.dtype)


class _ReadRecorder(TorchDispatchMode):
    def __init__(self, watched: set[tuple[str, int]]):
        super().__init__()
        self.watched = watched
        self.read: set[tuple[str, int]] = set()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        for leaf in tree_leaves((args, kwargs)):
            if isinstance(leaf, torch.Tensor) and leaf.device.type != "meta":
                sid = storage_id(leaf)
                if sid in self.watched:
                    self.read.add(sid)
        return func(*args, **kwargs)


class _CallRecorder:
    """Forward hooks that keep a stack of module paths, so a module held under two names
    is attributed to the path it was actually called through."""

    def __init__(self, root: nn.Module):
        self.paths: dict[int, list[str]] = {}
        self._objects = dict(root.named_modules(remove_duplicate=False))
        for path, mod in root.named_modules(remove_duplicate=False):
            self.paths.setdefault(id(mod), []).append(path)
        self.children: dict[int, dict[int, list[str]]] = {}
        seen: set[int] = set()
        self.handles = []
        self.stack: list[str] = []
        self.called: set[str] = set()
        for _, mod in root.named_modules(remove_duplicate=False):
            if id(mod) in seen:
                continue
            seen.add(id(mod))
            kids: dict[int, list[str]] = {}
            for name, child in mod._modules.items():
                if child is not None:
                    kids.setdefault(id(child), []).append(name)
            self.children[id(mod)] = kids
            self.handles.append(mod.register_forward_pre_hook(self._pre))
            self.handles.append(mod.register_forward_hook(self._post, always_call=True))

    def _resolve(self, mod: nn.Module) -> list[str]:
        if self.stack:
            parent = self.stack[-1]
            parent_obj = self._objects.get(parent)
            if parent_obj is not None:
                names = self.children.get(id(parent_obj), {}).get(id(mod))
                if names:
                    return [f"{parent}.{n}" if parent else n for n in names]
        return self.paths.get(id(mod), [])

    def _pre(self, mod, args):
        paths = self._resolve(mod)
        self.called.update(paths)
        self.stack.append(paths[0] if paths else "")

    def _post(self, mod, args, out):
        if self.stack:
            self.stack.pop()

    def close(self) -> None:
        for h in self.handles:
            h.remove()


@dataclass
class ReachabilityTrace:
    """What the probes read: state-dict keys by storage, and module paths called."""

    keys: list[str]  # every state-dict key, in state-dict order
    read_keys: set[str]
    called_paths: set[str]
    alias_groups: list[list[str]]  # keys that are the same view in the live policy
    probes: list[str]
    outputs: dict[str, torch.Tensor] = field(default_factory=dict)
    per_probe_read: dict[str, set[str]] = field(default_factory=dict)


def probe_inputs(policy: nn.Module, seed: int = 0, device: torch.device | str | None = None) -> list[Probe]:
    """Inputs that reach every optional path of the canonical batch.

    Views: main only (with the views the expert reads, which every probe has); every view
    present; every optional view present but masked for sample 0 (batch 2). Batch sizes 1 and
    2. Each with the fast and the reference sampler.
    """
    cfg = policy.config
    dev = torch.device(device) if device is not None else next(policy.parameters()).device
    size = cfg.backbone.image_size or 224
    # the policy cannot run without the views its expert reads, so every probe has them
    required = list(cfg.expert_views)
    optional = [v for v in policy.adapter.supported_views if v != MAIN_VIEW and v not in required]
    gen = torch.Generator().manual_seed(seed)

    def images(b: int, views: Iterable[str]) -> dict[str, torch.Tensor]:
        return {v: torch.randint(0, 256, (b, size, size, 3), generator=gen, dtype=torch.uint8).to(dev)
                for v in (MAIN_VIEW, *required, *views)}

    def batch(b: int, views, mask: bool | None) -> CanonicalBatch:
        instr = [PROBE_INSTRUCTIONS[i % len(PROBE_INSTRUCTIONS)] for i in range(b)]
        vm = {}
        if mask is not None:
            vm = {v: torch.tensor([i != 0 for i in range(b)], dtype=torch.bool, device=dev) for v in views}
        return CanonicalBatch(instr, images(b, views), vm)

    cases = [("b1-main", 1, [], None), ("b2-main", 2, [], None)]
    if optional:
        cases += [("b1-all-views", 1, optional, None), ("b2-all-views", 2, optional, None),
                  ("b2-optional-masked", 2, optional, True)]
        # each optional view alone, so a module used only for one view is seen even if
        # another view's presence would change the path
        if len(optional) > 1:
            cases += [(f"b2-only-{v}", 2, [v], None) for v in optional]
    a = cfg.action
    probes = []
    for fast in (True, False):
        for name, b, views, mask in cases:
            state = torch.randn(b, a.state_dim, generator=gen).to(dev) if a.state_dim else None
            noise = torch.randn(b, a.horizon, a.action_dim, generator=gen).to(dev)
            probes.append(Probe(f"{name}-{'fast' if fast else 'reference'}", batch(b, views, mask), state, noise, fast))
    return probes


def alias_groups(policy: nn.Module) -> list[list[str]]:
    """State-dict keys whose tensors are one and the same view (a module or tensor
    registered under several paths), in state-dict order."""
    groups: dict[tuple, list[str]] = {}
    for k, t in policy.state_dict(keep_vars=True).items():
        if t.numel() == 0:
            continue
        groups.setdefault(view_id(t), []).append(k)
    return [g for g in groups.values() if len(g) > 1]


def trace_reachability(policy: nn.Module, probes: list[Probe] | None = None, seed: int = 0) -> ReachabilityTrace:
    """Run ``policy.predict`` on every probe and record what it reads and calls."""
    policy.eval()
    probes = probes if probes is not None else probe_inputs(policy, seed=seed)
    state = policy.state_dict(keep_vars=True)
    by_storage: dict[tuple[str, int], list[str]] = {}
    for k, t in state.items():
        by_storage.setdefault(storage_id(t), []).append(k)
    calls = _CallRecorder(policy)
    read_keys: set[str] = set()
    per_probe: dict[str, set[str]] = {}
    outputs: dict[str, torch.Tensor] = {}
    try:
        for p in probes:
            rec = _ReadRecorder(set(by_storage))
            with rec:
                out = policy.predict(p.obs, p.state, noise=p.noise, fast=p.fast)
            outputs[p.name] = out.detach().cpu()
            keys = {k for sid in rec.read for k in by_storage[sid]}
            per_probe[p.name] = keys
            read_keys |= keys
    finally:
        calls.close()
    return ReachabilityTrace(keys=list(state), read_keys=read_keys, called_paths=set(calls.called),
                             alias_groups=alias_groups(policy), probes=[p.name for p in probes],
                             outputs=outputs, per_probe_read=per_probe)


def _owner(key: str) -> str:
    return key.rsplit(".", 1)[0] if "." in key else ""


def _under(key_or_path: str, module: str) -> bool:
    return module == "" or key_or_path == module or key_or_path.startswith(module + ".")


@dataclass
class Classification:
    """Every state-dict key as retained / training_only / alias (with its retained twin)."""

    classes: dict[str, str]
    twins: dict[str, str]  # alias key -> retained key it reproduces
    read: dict[str, bool]  # retained key -> read by the trace (False: kept only because its module is kept)
    pruned_modules: list[str]  # module paths the inference build leaves out

    def keys_of(self, cls: str) -> list[str]:
        return [k for k, c in self.classes.items() if c == cls]

    def to_json(self) -> dict[str, Any]:
        return {"classes": self.classes, "twins": self.twins, "pruned_modules": self.pruned_modules}


def classify(policy: nn.Module, trace: ReachabilityTrace) -> Classification:
    """Retained: read by the trace (one key per shared tensor). Alias: the same tensor
    under another path, reproducible from the retained key. Training-only: never read.

    Of the keys of one shared tensor, the retained one is the first (state-dict order)
    whose module was called through that path, else the first key.
    """
    classes: dict[str, str] = {}
    twins: dict[str, str] = {}
    grouped: set[str] = set()
    for group in trace.alias_groups:
        grouped.update(group)
        if not any(k in trace.read_keys for k in group):
            classes.update({k: TRAINING_ONLY for k in group})
            continue
        called = [k for k in group if _owner(k) in trace.called_paths]
        keep = called[0] if called else group[0]
        for k in group:
            if k == keep:
                classes[k] = RETAINED
            else:
                classes[k], twins[k] = ALIAS, keep
    for k in trace.keys:
        if k not in grouped:
            classes[k] = RETAINED if k in trace.read_keys else TRAINING_ONLY
    # the largest modules holding no retained key that were never called are left out
    module_paths = sorted({p for k in trace.keys for p in _prefixes(_owner(k))}, key=lambda p: (p.count("."), p))
    pruned: list[str] = []
    for path in module_paths:
        if not path or any(_under(path, q) for q in pruned):
            continue
        if any(_under(k, path) and classes[k] == RETAINED for k in trace.keys):
            continue
        if any(_under(c, path) for c in trace.called_paths):
            continue
        pruned.append(path)
    # a never-read key inside a kept module stays (the inference build has it)
    for k in trace.keys:
        if classes[k] == TRAINING_ONLY and not any(_under(k, q) for q in pruned):
            classes[k] = RETAINED
    read = {k: k in trace.read_keys for k, c in classes.items() if c == RETAINED}
    return Classification(classes=classes, twins=twins, read=read, pruned_modules=pruned)


def _prefixes(path: str) -> list[str]:
    parts = path.split(".") if path else []
    return [".".join(parts[: i + 1]) for i in range(len(parts))]
