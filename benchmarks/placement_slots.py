"""Which official slot every object of every recorded demonstration took: how often the target
was shown at each other object's spot, and at the spot LIBERO-PRO's swap suite moves it to.

    .venv/bin/python benchmarks/placement_slots.py DATASET [--task 0] [--out slots.json] [--repeats-out repeats.json]

A slot is the official init state 0 position of an object of ``libero_object``; each recorded
object is assigned the slot nearest to where it was placed (x-y).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter
from pathlib import Path
from typing import Any, Sequence

TARGET = "alphabet_soup_1"


def slot_table(recorded: Sequence[dict[str, Any]], official: dict[str, Sequence[float]],
               swap: dict[str, Sequence[float]], target: str = TARGET) -> dict[str, Any]:
    """``recorded``: rows of :func:`wamcore.eval.placements.recorded_placements`; ``official`` and
    ``swap``: object poses of each suite's init state 0."""
    def slot(p):
        return min(official, key=lambda n: math.dist(official[n][:2], p[:2]))

    swap_slots = {n: slot(p) for n, p in swap.items()}
    rows = []
    for r in recorded:
        s = {n: slot(p) for n, p in r["placement"].items()}
        rows.append({"key": r["key"], "slots": s, "shuffled": any(k != v for k, v in s.items())})
    return {"demonstrations": len(rows), "shuffled": sum(r["shuffled"] for r in rows),
            "target": target, "target_slot_counts": dict(Counter(r["slots"][target] for r in rows)),
            "swap_state0_slots": swap_slots,
            "target_at_swap_slot": sum(r["slots"][target] == swap_slots[target] for r in rows),
            "exact_swap_permutation": sum(r["slots"] == swap_slots for r in rows), "rows": rows}


def balanced_repeats(table: dict[str, Any], episodes: Sequence[int]) -> dict[str, int]:
    """``stage2.sampling.episode_repeats`` that even out the target's slots: each demonstration is
    listed (most common slot's count / its slot's count) times, rounded, so every slot the target
    was recorded at is seen about as often. ``episodes``: each row's episode index."""
    counts = table["target_slot_counts"]
    top = max(counts.values())
    rep = {str(e): max(1, round(top / counts[r["slots"][table["target"]]])) for e, r in zip(episodes, table["rows"])}
    return {e: n for e, n in rep.items() if n > 1}


def main(argv: list[str] | None = None) -> int:
    from wamcore.data.lerobot import LeRobotDataset
    from wamcore.eval.heldout import describe, official_spec
    from wamcore.eval.placements import recorded_placements
    from wamcore.io import atomic_write_json

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dataset", type=Path)
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--out", type=Path)
    p.add_argument("--repeats-out", type=Path, help="write balanced stage2.sampling.episode_repeats (JSON) here")
    args = p.parse_args(argv)
    ds = LeRobotDataset(args.dataset)
    placements = recorded_placements(ds)
    mine = [i for i, r in enumerate(placements) if r["task"] == args.task]
    rec = [placements[i] for i in mine]
    official = describe(official_spec("libero_object", args.task), "libero_object", args.task)["poses"][0]
    swap = describe(official_spec("libero_object_swap", args.task), "libero_object_swap", args.task)["poses"][0]
    table = slot_table(rec, official, swap)
    print("| slot | demonstrations with the target there |\n|---|---:|")
    for name, n in sorted(table["target_slot_counts"].items(), key=lambda kv: -kv[1]):
        print(f"| {name}{' (swap puts it here)' if name == table['swap_state0_slots'][TARGET] else ''} | {n} |")
    print(f"\n{table['shuffled']} of {table['demonstrations']} shuffled; the exact swap permutation of slots: "
          f"{table['exact_swap_permutation']}")
    if args.out:
        atomic_write_json(args.out, table)
    if args.repeats_out:
        repeats = balanced_repeats(table, [int(ds.episodes[i]["index"]) for i in mine])
        atomic_write_json(args.repeats_out, repeats)
        print(f"\nepisode repeats (stage2.sampling.episode_repeats): {len(repeats)} episodes listed more than once, "
              f"counts {dict(sorted(Counter(repeats.values()).items()))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
