"""Which official slot every object of every recorded demonstration took: how often the target
was shown at each other object's spot, and at the spot LIBERO-PRO's swap suite moves it to.

    .venv/bin/python benchmarks/placement_slots.py DATASET [--task 0] [--out slots.json]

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


def main(argv: list[str] | None = None) -> int:
    from wamcore.data.lerobot import LeRobotDataset
    from wamcore.eval.heldout import describe, official_spec
    from wamcore.eval.placements import recorded_placements
    from wamcore.io import atomic_write_json

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dataset", type=Path)
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    rec = [r for r in recorded_placements(LeRobotDataset(args.dataset)) if r["task"] == args.task]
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
    return 0


if __name__ == "__main__":
    sys.exit(main())
