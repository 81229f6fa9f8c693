"""The peers table: wamcore's learned policy, LeRobot peers and the replay baselines on the same keys.

    .venv/bin/python benchmarks/peers/table.py ROWS.json --out results/learn/peers

ROWS.json names each row's results folder and, where it has them, its training record and
latency probe, and which row the others are compared with:

    {"reference": "wamcore",
     "rows": [{"name": "wamcore", "eval": "...", "samples_seen": 48000, "train_s": 1318, "latency": "..."},
              {"name": "act", "eval": "...", "train_peer": "runs/peers/act/train_peer.json",
               "latency": "runs/peers/latency_act.json"},
              {"name": "replay nearest", "eval": "..."}]}

Every row's eval spec must pair with the reference row's (``wamcore compare`` refuses other
specs). Per row and suite: successes / episodes; samples seen and training time (from a
``benchmarks/peers/train.py`` record, or given); the server's median inference time per chunk
(``benchmarks/peers/latency.py``); and the exact McNemar test against the reference row
(discordant counts, p). Writes ``peers.json`` and ``peers.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from wamcore.eval.results import read_records
from wamcore.eval.stats import compare_folders
from wamcore.io import atomic_write_json, atomic_write_text


def _counts(folder: Path) -> dict[str, dict[str, int]]:
    recs = read_records(folder)
    if not recs:
        raise SystemExit(f"{folder}: no results.jsonl rows")
    out: dict[str, dict[str, int]] = {}
    for r in recs:
        s = out.setdefault(r["suite"], {"successes": 0, "episodes": 0})
        s["successes"] += bool(r["success"])
        s["episodes"] += 1
    return out


def build(spec: dict) -> dict:
    rows = spec["rows"]
    ref = next((r for r in rows if r["name"] == spec["reference"]), None)
    if ref is None:
        raise SystemExit(f"reference {spec['reference']!r} is not a row name ({[r['name'] for r in rows]})")
    table = []
    for r in rows:
        row = {"name": r["name"], "eval": r["eval"], "suites": _counts(Path(r["eval"]))}
        if r.get("train_peer"):
            rec = json.loads(Path(r["train_peer"]).read_text())
            row.update(samples_seen=rec["samples_seen"], train_s=rec["train_loop_s"] or rec["wall_s"],
                       steps=rec["steps"], batch_size=rec["batch_size"])
        for k in ("samples_seen", "train_s", "steps", "batch_size", "note"):
            if k in r:
                row[k] = r[k]
        if r.get("latency"):
            lat = json.loads(Path(r["latency"]).read_text())
            row["infer_ms_p50"] = lat["infer_ms"]["p50"]
            row["round_trip_ms_p50"] = lat["round_trip_ms"]["p50"]
            row["chunk_shape"] = lat.get("chunk_shape")
        if r is not ref:
            cmp = compare_folders(ref["eval"], r["eval"])
            row["vs_reference"] = {s["group"]: {"only_reference": s["b_only_a"], "only_this": s["c_only_b"],
                                                "p_value": s["p_value"]} for s in cmp["suites"]}
        table.append(row)
    return {"reference": spec["reference"], "rows": table}


def markdown(result: dict) -> str:
    table = result["rows"]
    suites = [s for s in dict.fromkeys(s for t in table for s in t["suites"])]
    head = (["policy"] + suites + ["samples seen", "training s", "inference ms / chunk (p50)"]
            + [f"vs {result['reference']}, {s} (only {result['reference']} / only this, p)" for s in suites])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for t in table:
        cells = [t["name"]]
        for s in suites:
            v = t["suites"].get(s)
            cells.append(f"{v['successes']} / {v['episodes']}" if v else "")
        cells.append(f"{t['samples_seen']:,}" if "samples_seen" in t else "")
        cells.append(f"{t['train_s']:,.0f}" if "train_s" in t else "")
        cells.append(f"{t['infer_ms_p50']:.0f}" if "infer_ms_p50" in t else "")
        for s in suites:
            v = t.get("vs_reference", {}).get(s)
            cells.append(f"{v['only_reference']} / {v['only_this']}, p = {v['p_value']:.2g}" if v else "")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("rows", type=Path)
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    result = build(json.loads(args.rows.read_text()))
    md = markdown(result)
    print(md)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(args.out / "peers.json", result)
        atomic_write_text(args.out / "peers.md", md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
