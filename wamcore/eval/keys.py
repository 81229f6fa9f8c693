"""Episode keys (suite, task, episode) and deterministic sharding."""

from __future__ import annotations

from wamcore.eval.spec import EvalSpec


def parse_shard(text: str | None) -> tuple[int, int] | None:
    """``"K/N"`` with 0 <= K < N (0-based), or None."""
    if text is None:
        return None
    try:
        k, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise ValueError(f"--shard {text!r}: expected K/N with integers, e.g. 0/2") from None
    if n < 1 or not 0 <= k < n:
        raise ValueError(f"--shard {text!r}: need 0 <= K < N (shards are 0-based)")
    return k, n


def all_keys(spec: EvalSpec, tasks) -> list[tuple[str, int, int]]:
    """Every episode key in spec order: suites as listed, tasks as resolved, then trial index."""
    return [(t.suite, t.task, e) for t in tasks for e in range(spec.trials_per_task)]


def shard_keys(keys: list, shard: tuple[int, int] | None) -> list:
    """Round robin over the sorted keys: disjoint shards whose union is every key."""
    if shard is None:
        return list(keys)
    k, n = shard
    return sorted(keys)[k::n]


def expected_keys_count(spec: EvalSpec) -> int | None:
    try:
        from wamcore.eval.libero_env import resolve_tasks

        return len(resolve_tasks(spec)) * spec.trials_per_task
    except Exception:
        return None
