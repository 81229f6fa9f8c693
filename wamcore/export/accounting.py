"""Unique parameter counts per module group, raw (training checkpoint) and deploy (export)."""

from __future__ import annotations

from typing import Mapping, Sequence

from wamcore.export.reachability import ALIAS, RETAINED, TRAINING_ONLY


def module_group(key: str) -> str:
    """A readable group for a state-dict key: backbone towers, queries, alignment, the
    encoder, the three world-model parts, mapper, expert."""
    parts = key.split(".")
    if parts[0] == "adapter":
        if parts[1] == "backbone" and len(parts) > 2:
            return f"adapter.backbone.{parts[2]}"
        if parts[1] in ("latent_action_queries", "flow_queries"):
            return "adapter.queries"
        return f"adapter.{parts[1]}"
    if parts[0] == "world" and len(parts) > 1:
        return f"world.{parts[1]}"
    return parts[0]


def count_table(numel: Mapping[str, int], classes: Mapping[str, str]) -> dict:
    """Raw unique (retained + training-only: aliases are the same tensor again) and deploy
    unique (retained) element counts, per group and in total."""
    groups: dict[str, dict[str, int]] = {}
    for k, n in numel.items():
        c = classes[k]
        g = groups.setdefault(module_group(k), {"raw": 0, "deploy": 0, "training_only": 0, "alias": 0,
                                                "keys": 0})
        g["keys"] += 1
        if c == ALIAS:
            g["alias"] += n
            continue
        g["raw"] += n
        if c == RETAINED:
            g["deploy"] += n
        elif c == TRAINING_ONLY:
            g["training_only"] += n
    raw = sum(g["raw"] for g in groups.values())
    deploy = sum(g["deploy"] for g in groups.values())
    return {
        "groups": groups,
        "raw_unique_params": raw,
        "deploy_unique_params": deploy,
        "training_only_params": sum(g["training_only"] for g in groups.values()),
        "alias_params": sum(g["alias"] for g in groups.values()),
        "change_pct": (100.0 * (deploy - raw) / raw) if raw else 0.0,
        "keys": {c: sum(1 for k in numel if classes[k] == c) for c in (RETAINED, TRAINING_ONLY, ALIAS)},
    }


def format_millions(n: int) -> str:
    return f"{n / 1e6:,.1f}M"


def table3(rows: Sequence[tuple[str, int]], reference: int | None = None) -> str:
    """Rows of (artifact, unique params) as the paper's table 3, change relative to the
    first row (or ``reference``)."""
    ref = reference if reference is not None else (rows[0][1] if rows else 0)
    width = max([len("Artifact")] + [len(r[0]) for r in rows])
    lines = [f"{'Artifact':<{width}}  {'Unique parameters':>18}  {'Change':>8}"]
    for i, (name, n) in enumerate(rows):
        change = "--" if (i == 0 and reference is None) else f"{100.0 * (n - ref) / ref:+.1f}%"
        lines.append(f"{name:<{width}}  {format_millions(n):>18}  {change:>8}")
    return "\n".join(lines)
