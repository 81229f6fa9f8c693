"""The policy lever table: each lever's closed-loop result beside its base, on paired keys.

    .venv/bin/python benchmarks/policy_levers.py LEVERS.json [--out results/learn/levers]

LEVERS.json lists the rows, each a results folder of ``wamcore eval`` (or of a recipe's ``eval``
/ ``own`` step) and where its time went:

    {"base": "base",
     "rows": [{"name": "base", "what": "6 demos, ...", "eval": "runs/r2/base/eval/own_subgoal/step-00003000",
               "timings": "runs/r2/base/timings.json", "cost": ["stage2_subgoal"]},
              {"name": "t0", "what": "sample_temperature 0", "eval": "runs/r2/base/eval/own_t0",
               "same_training_as": "base"}]}

For every row: successes / episodes per suite, the time its training and recording cost (the
named entries of its recipe's ``timings.json``; a row that only changes inference costs
nothing more), and the exact McNemar test against the base row on the paired keys
(``wamcore compare``'s; a row with ``"paired": false`` starts from other placements under the same
keys, so it gets no test against the base, and ``"vs": NAME`` tests it against that row instead),
and, where a row names one, the open-loop action error of ``wamcore learn open-loop --json-out``
over the mean-action baseline's, and where the records say where the gripper first closed
(``approach``), how often that was over the target. Writes ``levers.json`` and ``levers.md`` into ``--out`` and
prints the table. ``--split val``: every row must be evaluated on a validation split (its eval
spec's ``split`` starts with ``val``; docs/protocol.md), or the table is refused naming the row.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from wamcore.eval.results import grasp_summary, read_records
from wamcore.eval.stats import compare_folders
from wamcore.io import atomic_write_json, atomic_write_text


def _row(row: dict, base_eval: str | None, evals: dict[str, str]) -> dict:
    folder = Path(row["eval"])
    recs = read_records(folder)
    if not recs:
        raise SystemExit(f"{folder}: no results.jsonl rows")
    suites: dict[str, list[int]] = {}
    for r in recs:
        s = suites.setdefault(r["suite"], [0, 0])
        s[0] += bool(r["success"])
        s[1] += 1
    cost = None
    if row.get("timings"):
        t = json.loads(Path(row["timings"]).read_text())
        missing = [k for k in row.get("cost", []) if k not in t]
        if missing:
            raise SystemExit(f"{row['timings']}: no timing {missing} (has {sorted(t)})")
        cost = round(sum(t[k] for k in row.get("cost", [])), 1)
    from wamcore.eval.results import read_spec

    split = read_spec(folder).split
    out = {"name": row["name"], "what": row.get("what", ""), "eval": str(folder), "split": split,
           "suites": {k: {"successes": v[0], "episodes": v[1]} for k, v in suites.items()},
           "cost_s": cost, "same_training_as": row.get("same_training_as"), "paired": row.get("paired", True)}
    grasp = grasp_summary(recs)  # evaluations made before records kept the approach have none
    if grasp is not None:
        out["grasp"] = grasp
    if row.get("open_loop"):  # wamcore learn open-loop --json-out: error over the mean-action baseline's
        ol = json.loads(Path(row["open_loop"]).read_text())
        out["open_loop_ratio"] = {k: round(v, 3) for k, v in ol["ratio"].items()}
    ref = evals[row["vs"]] if row.get("vs") else (base_eval if row.get("paired", True) else None)
    if ref is not None and ref != str(folder):
        cmp = compare_folders(ref, folder)["pooled"]
        out["vs_base"] = {"only_base": cmp["b_only_a"], "only_lever": cmp["c_only_b"], "p_value": cmp["p_value"],
                          "reference": row.get("vs")}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("levers", type=Path)
    p.add_argument("--out", type=Path)
    p.add_argument("--split", help="every row's eval spec must have a split starting with this (val)")
    args = p.parse_args(argv)
    spec = json.loads(args.levers.read_text())
    rows = spec["rows"]
    base = next((r for r in rows if r["name"] == spec.get("base")), None)
    base_eval = str(Path(base["eval"])) if base else None
    evals = {r["name"]: str(Path(r["eval"])) for r in rows}
    unknown = [r["vs"] for r in rows if r.get("vs") and r["vs"] not in evals]
    if unknown:
        raise SystemExit(f"{args.levers}: 'vs' names no row: {unknown}")
    table = [_row(r, base_eval, evals) for r in rows]
    if args.split:  # issue 39: every choice on val; a row on the test keys would be a choice made on test
        off = [f"{t['name']} ({t['eval']}: split {t['split']!r})" for t in table
               if not (t["split"] or "").startswith(args.split)]
        if off:
            raise SystemExit(f"{args.levers}: rows not evaluated on a {args.split!r} split: {off}")
    suites = sorted({s for t in table for s in t["suites"]})
    head = (["lever", "what", "split"] + [f"{s} (successes / episodes)" for s in suites]
            + ["train + record s", f"vs {spec.get('base')} (only base / only lever, p)",
               "open-loop error / mean-action's (translation, rotation, gripper)",
               "reached the target / first close over it / beside / never (median x-y cm)"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for t in table:
        cells = [t["name"], t["what"], t["split"] or "(none: official init states)"]
        for s in suites:
            v = t["suites"].get(s)
            cells.append(f"{v['successes']} / {v['episodes']}" if v else "")
        cells.append(f"{t['cost_s']:,.0f}" if t["cost_s"] is not None else
                     (f"(that of {t['same_training_as']})" if t["same_training_as"] else ""))
        vs = t.get("vs_base")
        cells.append((f"vs {vs['reference']}: " if vs and vs["reference"] else "") +
                     f"{vs['only_base']} / {vs['only_lever']}, p = {vs['p_value']:.3g}" if vs else
                     ("other placements: not paired" if t["paired"] is False else ""))
        ol = t.get("open_loop_ratio")
        cells.append(f"{ol['translation']:.2f}, {ol['rotation']:.2f}, {ol['gripper']:.2f}" if ol else "")
        g = t.get("grasp")
        cells.append(f"{g['reached_object']} / {g['closed_over_object']} / {g['closed_beside']} / {g['never_closed']}"
                     + (f" ({100 * g['median_close_xy_m']:.1f})" if g["median_close_xy_m"] is not None else "")
                     if g else "")
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    md = "\n".join(lines) + "\n"
    print(md)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(args.out / "levers.json", {"base": spec.get("base"), "rows": table})
        atomic_write_text(args.out / "levers.md", md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
