"""Clause 27: a second process, with another string-hash seed, prepares the same inputs.

A training process and a deployment process are different Python processes with different
``PYTHONHASHSEED`` values, so anything ordered by a ``set`` of strings (the view names) can
come out in another order in each: every process agrees with itself, and only a second
process shows it. The suite finds a hash seed under which a set of the adapter's view names
iterates in another order than here, prepares a fixed batch there and compares digests.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import subprocess
import sys
from typing import Any

import torch

from wamcore.adapter import BackboneAdapter
from wamcore.contract.clauses._base import ContractSubject, _call, _violate
from wamcore.contract.strategies import BatchRecipe

#: seconds the second process may take (imports torch and transformers, builds tiny presets)
SUBPROCESS_TIMEOUT_S = 240

_digests: dict[tuple[str, str, int], dict[str, Any]] = {}

_SCRIPT = r"""
import importlib, importlib.util, json, sys
# the parent's import path, so an adapter it imported from a source folder imports here too
sys.path[:0] = [p for p in json.loads(sys.argv[2]) if p not in sys.path]
import torch
torch.set_num_threads(1)
from wamcore.contract.clauses.processes import prepared_digest
out = {}
for key, module, file, qualname in json.loads(sys.argv[1]):
    try:
        try:
            mod = importlib.import_module(module)
        except ImportError:
            spec = importlib.util.spec_from_file_location(module, file)
            mod = importlib.util.module_from_spec(spec)
            sys.modules[module] = mod
            spec.loader.exec_module(mod)
        obj = mod
        for part in qualname.split("."):
            obj = getattr(obj, part)
        out[key] = prepared_digest(obj)
    except Exception as exc:
        out[key] = {"error": f"{type(exc).__name__}: {exc}"}
print("WAMCORE-DIGESTS " + json.dumps(out))
"""


def _batch(views: tuple[str, ...]):
    """Every view, each of its own size (so a swap of two views changes token counts and
    pixel order), the wrist camera missing in one sample."""
    sizes = ((40, 56),) + tuple((32 + 8 * k, 24 + 8 * k) for k in range(1, len(views)))
    present = (True, False) if "wrist" in views else None
    return BatchRecipe(("put the bowl on the plate", "open the drawer"), views, 40, 56, 27, present,
                       sizes if len(views) > 1 else None, "scene").build()


def _tensors(x: Any, prefix: str) -> dict[str, torch.Tensor]:
    if isinstance(x, torch.Tensor):
        return {prefix: x}
    if isinstance(x, (list, tuple)):
        return {k: v for i, item in enumerate(x) for k, v in _tensors(item, f"{prefix}[{i}]").items()}
    if isinstance(x, dict):
        return {k: v for name in sorted(x) for k, v in _tensors(x[name], f"{prefix}.{name}").items()}
    return {}


def prepared_digest(cls: type[BackboneAdapter]) -> dict[str, Any]:
    """A digest of ``prepare`` on the fixed batch for the tiny preset (seed 0): per tensor,
    its shape, dtype and a hash of its bytes; and the order of a set of the view names."""
    adapter = cls(cls.tiny_spec(seed=0))
    prepared = adapter.prepare(_batch(adapter.supported_views))
    parts = {"input_ids": prepared.input_ids, "attention_mask": prepared.attention_mask,
             **_tensors(prepared.model_kwargs, "model_kwargs")}
    out = {}
    for name, t in parts.items():
        t = t.detach().cpu().contiguous()
        raw = t.view(torch.uint8) if t.dtype != torch.bool else t.to(torch.uint8)
        out[name] = f"{tuple(t.shape)} {str(t.dtype)} {hashlib.sha256(raw.numpy().tobytes()).hexdigest()[:16]}"
    return {"tensors": out, "set_order": list(set(adapter.supported_views))}


def _other_hash_seed(view_sets: list[list[str]]) -> int:
    return _other_hash_seed_of(tuple(tuple(v) for v in view_sets))


@functools.lru_cache(maxsize=None)
def _other_hash_seed_of(view_sets: tuple[tuple[str, ...], ...]) -> int:
    """A PYTHONHASHSEED under which a set of each tuple of view names iterates in another
    order than in this process (where one can)."""
    view_sets = [list(v) for v in view_sets]
    here = [list(set(v)) for v in view_sets]
    probe = "import json,sys; print(json.dumps([list(set(v)) for v in json.loads(sys.argv[1])]))"
    for seed in range(1, 200):
        env = {**os.environ, "PYTHONHASHSEED": str(seed)}
        out = subprocess.run([sys.executable, "-S", "-c", probe, json.dumps(view_sets)], env=env,
                             capture_output=True, text=True, timeout=30, check=True).stdout
        there = json.loads(out)
        if all(a != b or len(a) < 2 for a, b in zip(here, there)):
            return seed
    return 1


def _key(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


#: second processes started ahead of their clause (pytest_plugin starts one per session), by seed
_pending: dict[tuple[tuple[str, ...], int], subprocess.Popen] = {}


def _start_second_process(classes: list[type[BackboneAdapter]], hash_seed: int) -> subprocess.Popen:
    items = [(_key(c), c.__module__, getattr(sys.modules.get(c.__module__), "__file__", None), c.__qualname__)
             for c in classes]
    env = {**os.environ, "PYTHONHASHSEED": str(hash_seed), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-c", _SCRIPT, json.dumps(items), json.dumps(sys.path)], env=env,
                            stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _collect(proc: subprocess.Popen, hash_seed: int) -> dict[str, Any]:
    try:
        stdout, stderr = proc.communicate(timeout=SUBPROCESS_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise RuntimeError(f"the second process (PYTHONHASHSEED={hash_seed}) did not finish in "
                           f"{SUBPROCESS_TIMEOUT_S} s") from None
    line = next((ln for ln in stdout.splitlines() if ln.startswith("WAMCORE-DIGESTS ")), None)
    if proc.returncode != 0 or line is None:
        raise RuntimeError(f"the second process (PYTHONHASHSEED={hash_seed}) failed with exit status "
                           f"{proc.returncode}: {stderr.strip()[-600:]}")
    return json.loads(line.split(" ", 1)[1])


def _plan(cls: type[BackboneAdapter]) -> tuple[list[type[BackboneAdapter]], int]:
    """The classes one second process prepares for (every installed adapter, when ``cls`` is
    one: the imports are the cost) and its hash seed."""
    from wamcore.plugins import get_adapter_class, list_adapters

    installed = []
    for info in list_adapters():
        try:
            installed.append(get_adapter_class(info.name))
        except Exception:  # an adapter that does not import is its own run's problem
            continue
    batch = installed if any(c is cls for c in installed) else [cls]
    views = sorted({tuple(c.supported_views) for c in batch})
    return batch, _other_hash_seed([list(v) for v in views])


def prefetch(cls: type[BackboneAdapter]) -> None:
    """Start the second process for ``cls`` now, so it runs beside the other clauses."""
    batch, seed = _plan(cls)
    key = (tuple(_key(c) for c in batch), seed)
    if key not in _pending and (_key(cls), "", seed) not in _digests:
        _pending[key] = _start_second_process(batch, seed)


def _run_second_process(batch: list[type[BackboneAdapter]], seed: int) -> dict[str, Any]:
    key = (tuple(_key(c) for c in batch), seed)
    proc = _pending.pop(key, None) or _start_second_process(batch, seed)
    return _collect(proc, seed)


def check_processes(subject: ContractSubject, examples: int) -> dict[str, Any]:
    cls = subject.adapter_cls
    batch, seed = _plan(cls)
    if (_key(cls), "", seed) not in _digests:
        got = _call("the second process", _run_second_process, batch, seed)
        for c in batch:
            if _key(c) in got:
                _digests[(_key(c), "", seed)] = got[_key(c)]
    there = _digests.get((_key(cls), "", seed))
    if there is None or "error" in there:
        raise _violate("processes", f"the second process (PYTHONHASHSEED={seed}) could not build the tiny preset and "
                       f"prepare the batch: {(there or {}).get('error', 'no result')}")
    here = _call("building the tiny preset and prepare()", prepared_digest, cls)
    if here["tensors"] != there["tensors"]:
        diff = [k for k in sorted(set(here["tensors"]) | set(there["tensors"]))
                if here["tensors"].get(k) != there["tensors"].get(k)]
        raise _violate("processes", f"another process (PYTHONHASHSEED={seed}, where a set of the view names iterates "
                       f"as {there['set_order']} and here as {here['set_order']}) prepares the same batch differently: "
                       f"{', '.join(diff[:4])} differ. Something is ordered by a set or by hash(): a training and a "
                       "deployment process would put the views (or tokens) in different slots; iterate "
                       "supported_views or sorted() instead")
    return {"hash_seed": seed, "tensors": len(here["tensors"])}
