"""Unique parameter counts of the paper-size policies, raw and deploy, per module group.

Real configs (/work/shared/configs) with the paper's expert and decoder sizes
(``paper_policy_config``), built on the meta device: no weights are read or allocated.
Which keys are deployable comes from the reachability trace of the same adapter's tiny
preset (same classes, test sizes): a real key takes the class of the tiny keys with the
same path pattern (layer indices wildcarded). A pattern the tiny trace never saw is counted
as ``unmatched`` and kept in the deploy count (the conservative side).

    python benchmarks/param_accounting.py [--out results/param_accounting]
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import torch
from tqdm import tqdm

CONFIGS = Path("/work/shared/configs")
PAPER = {  # table 3 of the paper (millions of unique parameters)
    ("qwen3vl", "raw"): 2555.2,
    ("qwen35", "raw"): 1883.8,
    ("qwen35", "deploy"): 1472.6,
}
CASES = (("qwen3vl", "Qwen3-VL-2B-Instruct", "Qwen3-VL-2B"), ("qwen35", "Qwen3.5-0.8B", "Qwen3.5-0.8B"))


def pattern(key: str) -> str:
    return re.sub(r"\.\d+(?=\.|$)", ".#", key)


def tiny_classes(adapter: str) -> dict[str, set[str]]:
    """Key pattern -> classes, from tracing the tiny preset of ``adapter``."""
    from wamcore.export.reachability import classify, trace_reachability
    from wamcore.policy.model import WorldActionPolicy
    from wamcore.policy.presets import tiny_policy_config

    torch.manual_seed(0)
    policy = WorldActionPolicy(tiny_policy_config(adapter)).eval()
    cls = classify(policy, trace_reachability(policy))
    out: dict[str, set[str]] = {}
    for k, c in cls.classes.items():
        out.setdefault(pattern(k), set()).add(c)
    return out


def meta_state(adapter: str, folder: Path, vision_folder: Path) -> tuple[dict[str, int], list[list[str]], object]:
    """key -> numel of the whole training policy at real size, built on meta, and the keys
    that are one tensor under several paths (tied parameters)."""
    import transformers
    from transformers import AutoConfig, DINOv3ViTModel

    from wamcore.action.dit import FlowDiTExpert
    from wamcore.plugins import get_adapter_class
    from wamcore.policy.presets import paper_policy_config
    from wamcore.specs import HiddenAlignment
    from wamcore.world.mapper import LatentMapper
    from wamcore.world.model import LatentWorldModel

    cfg = paper_policy_config(adapter, model=str(folder))
    adapter_cls = get_adapter_class(adapter)
    model_cls = getattr(transformers, adapter_cls.backbone_class)
    hf_cfg = AutoConfig.from_pretrained(str(folder))
    parts: dict[str, torch.nn.Module] = {}
    with torch.device("meta"):
        parts["adapter.backbone."] = model_cls._from_config(hf_cfg, dtype=torch.bfloat16)
        parts["encoder.model."] = DINOv3ViTModel._from_config(AutoConfig.from_pretrained(str(vision_folder)))
        parts["world."] = LatentWorldModel(cfg.world)
        parts["mapper."] = LatentMapper(cfg.mapper)
        parts["expert."] = FlowDiTExpert(cfg.expert)
    numel: dict[str, int] = {}
    ident: dict[int, list[str]] = {}
    for prefix, mod in parts.items():
        for k, t in mod.state_dict(keep_vars=True).items():
            numel[prefix + k] = t.numel()
            ident.setdefault(id(t), []).append(prefix + k)
    # what the adapter base class adds: the two query groups and the hidden-size alignment
    text = hf_cfg.get_text_config() if hasattr(hf_cfg, "get_text_config") else hf_cfg.text_config
    hidden = int(text.hidden_size)
    numel["adapter.latent_action_queries"] = cfg.layout.num_latent_action * hidden
    numel["adapter.flow_queries"] = cfg.layout.num_flow * hidden
    align = HiddenAlignment.resolve(hidden, cfg.core_width, cfg.backbone.alignment)
    if align.projection != "identity":
        numel["adapter.align.weight"] = hidden * cfg.core_width
        numel["adapter.align.bias"] = cfg.core_width
    return numel, [g for g in ident.values() if len(g) > 1], cfg


def account(adapter: str, folder: Path, vision_folder: Path) -> dict:
    from wamcore.export.accounting import count_table
    from wamcore.export.reachability import ALIAS, RETAINED

    numel, tied, cfg = meta_state(adapter, folder, vision_folder)
    tiny = tiny_classes(adapter)
    classes, unmatched = {}, []
    for k in numel:
        seen = tiny.get(pattern(k))
        if seen is None or len(seen) != 1:
            unmatched.append(k)
            classes[k] = RETAINED
        else:
            classes[k] = next(iter(seen))
    for group in tied:  # tied at real size: one copy is the tensor, the rest aliases
        for k in group[1:]:
            classes[k] = ALIAS
    table = count_table(numel, classes)
    table["unmatched_keys"] = unmatched
    table["unmatched_params"] = sum(numel[k] for k in unmatched)
    table["tied_groups"] = tied
    table["policy_config"] = cfg.to_json_dict()
    return table


def main(argv: list[str] | None = None) -> int:
    from wamcore.export.accounting import format_millions
    from wamcore.io import atomic_folder, atomic_write_json

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--configs", default=str(CONFIGS), help="folder of the real model configs")
    ap.add_argument("--vision", default="dinov3-vitb16-pretrain-lvd1689m")
    ap.add_argument("--out", default="results/param_accounting", help="folder for results.json and the configs")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    root = Path(args.configs)
    results = {}
    for adapter, folder, label in tqdm(CASES, desc="policies"):
        results[adapter] = {"label": label, "model_config": str(root / folder),
                            **account(adapter, root / folder, root / args.vision)}

    ref = results["qwen3vl"]["raw_unique_params"]
    print("\nTable 3 (unique parameters; change from the Qwen3-VL-2B raw policy)")
    print(f"{'Artifact':<30} {'measured':>11} {'change':>8}   {'paper':>10} {'change':>8}")
    paper_ref = PAPER[("qwen3vl", "raw")]
    for adapter, _, label in CASES:
        for kind in ("raw", "deploy"):
            n = results[adapter][f"{kind}_unique_params"]
            p = PAPER.get((adapter, kind))
            ch = "--" if (adapter, kind) == ("qwen3vl", "raw") else f"{100 * (n - ref) / ref:+.1f}%"
            pch = "" if p is None else ("--" if (adapter, kind) == ("qwen3vl", "raw") else
                                        f"{100 * (p - paper_ref) / paper_ref:+.1f}%")
            print(f"{label + ' ' + kind:<30} {format_millions(n):>11} {ch:>8}   "
                  f"{(f'{p:,.1f}M' if p else 'n/a'):>10} {pch:>8}")
    for adapter, _, label in CASES:
        r = results[adapter]
        print(f"\n{label}: per module group (raw / deploy / training-only, millions)")
        for g, v in sorted(r["groups"].items()):
            print(f"  {g:<36} {v['raw'] / 1e6:>10.2f} {v['deploy'] / 1e6:>10.2f} {v['training_only'] / 1e6:>10.2f}")
        print(f"  keys: {r['keys']}; tied groups: {len(r['tied_groups'])}; "
              f"unmatched keys: {len(r['unmatched_keys'])} ({r['unmatched_params'] / 1e6:.2f}M)")
    out = Path(args.out)
    with atomic_folder(out, overwrite=True) as tmp:
        atomic_write_json(tmp / "results.json", {"paper_millions": {f"{a}:{k}": v for (a, k), v in PAPER.items()},
                                                 "results": results})
        for adapter in results:
            atomic_write_json(tmp / f"policy_config_{adapter}.json", results[adapter]["policy_config"])
    print(f"\nwrote {out}/results.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
