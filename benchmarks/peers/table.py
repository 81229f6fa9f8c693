"""The peers table: wamcore's draws, LeRobot peers' draws and the replay baselines on the same keys.

    .venv/bin/python benchmarks/peers/table.py ROWS.json --out results/learn/peers

ROWS.json names, per row, its draws (each a results folder and, where it has them, the
recording it was trained on, its training record and latency probe), and which row the others
are compared with:

    {"reference": "wamcore",
     "rows": [{"name": "wamcore", "draws": [{"eval": "...", "recording": "runs/roam/draw0/dataset",
                                             "samples_seen": 64000, "train_s": 1826}, ...]},
              {"name": "act", "peer": true,
               "draws": [{"eval": "...", "recording": "runs/roam/draw0/dataset",
                          "train_peer": "runs/peers/act0/train_peer.json", "latency": "..."}, ...]},
              {"name": "replay nearest", "eval": "..."}]}

A row with ``eval`` instead of ``draws`` is one draw. Every eval spec must pair with the
reference row's (``wamcore compare`` refuses other specs). A peer draw whose training record was
made on another recording than the one its entry names (``recording_digest`` of
``benchmarks/peers/train.py``), or that has no such digest, is refused. Per row and suite:
successes / episodes of each draw, the mean and range over draws; samples and epochs seen and
training time; the server's median inference time per chunk; the exact McNemar test of each
draw i against the reference's draw i (draw i of every row is on recording i); and, for the
reference row's best
and worst draw on each suite, the exact McNemar test against the better peer's best draw (the
peer row with the higher mean there). Writes ``peers.json`` and ``peers.md`` into ``--out``.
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


def _draw(r: dict, where: str) -> dict:
    d = {"eval": r["eval"], "suites": _counts(Path(r["eval"]))}
    if r.get("train_peer"):
        rec = json.loads(Path(r["train_peer"]).read_text())
        digest = (rec.get("dataset") or {}).get("recording_digest")
        if r.get("recording"):
            from wamcore.data.lerobot import recording_digest

            want = recording_digest(r["recording"])
            if digest != want:
                raise SystemExit(f"{where}: {r['train_peer']} was trained on "
                                 f"{(rec.get('dataset') or {}).get('path')!r} ({digest or 'no recording digest'}), "
                                 f"not on the recording this entry names, {r['recording']} ({want})")
        d.update(samples_seen=rec["samples_seen"], train_s=rec["train_loop_s"] or rec["wall_s"],
                 steps=rec["steps"], batch_size=rec["batch_size"], epochs=rec.get("epochs"))
    for k in ("samples_seen", "train_s", "steps", "batch_size", "epochs", "note", "recording"):
        if k in r:
            d[k] = r[k]
    if r.get("latency"):
        lat = json.loads(Path(r["latency"]).read_text())
        d["infer_ms_p50"] = lat["infer_ms"]["p50"]
        d["round_trip_ms_p50"] = lat["round_trip_ms"]["p50"]
        d["chunk_shape"] = lat.get("chunk_shape")
    return d


def _rate(d: dict, suite: str) -> float | None:
    v = d["suites"].get(suite)
    return v["successes"] / v["episodes"] if v and v["episodes"] else None


def build(spec: dict) -> dict:
    rows = spec["rows"]
    names = [r["name"] for r in rows]
    if spec["reference"] not in names:
        raise SystemExit(f"reference {spec['reference']!r} is not a row name ({names})")
    table = []
    for r in rows:
        entries = r.get("draws") or ([{k: v for k, v in r.items() if k not in ("name", "peer")}] if "eval" in r else [])
        if not entries:
            raise SystemExit(f"row {r['name']!r}: give 'eval' or a non-empty 'draws' list")
        if r.get("peer") and any("train_peer" in e and "recording" not in e for e in entries):
            raise SystemExit(f"row {r['name']!r}: a peer draw must name the recording it was trained on ('recording')")
        draws = [_draw(e, f"row {r['name']!r} draw {i}") for i, e in enumerate(entries)]
        row = {"name": r["name"], "peer": bool(r.get("peer")), "draws": draws, "suites": {}}
        for suite in dict.fromkeys(s for d in draws for s in d["suites"]):
            rates = [x for x in (_rate(d, suite) for d in draws) if x is not None]
            row["suites"][suite] = {"mean": sum(rates) / len(rates), "min": min(rates), "max": max(rates),
                                    "draws": [d["suites"].get(suite) for d in draws]}
        for k in ("samples_seen", "train_s", "epochs", "infer_ms_p50"):
            vals = [d[k] for d in draws if d.get(k) is not None]
            if vals:
                row[k] = sum(vals) / len(vals)
        table.append(row)
    ref = next(t for t in table if t["name"] == spec["reference"])
    for t in table:  # draw i of every row against the reference's draw i (the same recording's)
        if t is ref:
            continue
        t["vs_reference"] = {}
        for i, (mine, theirs) in enumerate(zip(t["draws"], ref["draws"])):
            for g in compare_folders(theirs["eval"], mine["eval"])["suites"]:
                t["vs_reference"].setdefault(g["group"], []).append(
                    {"draw": i, "only_reference": g["b_only_a"], "only_this": g["c_only_b"], "p_value": g["p_value"]})
    peers = [t for t in table if t["peer"]]
    versus = {}
    for suite in ref["suites"]:
        contenders = [t for t in peers if suite in t["suites"]]
        if not contenders:
            continue
        better = max(contenders, key=lambda t: t["suites"][suite]["mean"])
        their = max(better["draws"], key=lambda d: _rate(d, suite) or 0.0)
        ranked = sorted(ref["draws"], key=lambda d: _rate(d, suite) or 0.0)
        out = {"peer": better["name"], "peer_draw": their["eval"]}
        for label, d in (("best", ranked[-1]), ("worst", ranked[0])):
            cmp = compare_folders(d["eval"], their["eval"])
            g = next(x for x in cmp["suites"] if x["group"] == suite)
            out[label] = {"draw": d["eval"], "only_reference": g["b_only_a"], "only_peer": g["c_only_b"],
                          "p_value": g["p_value"]}
        versus[suite] = out
    return {"reference": spec["reference"], "rows": table, "versus_better_peer": versus}


def markdown(result: dict) -> str:
    table = result["rows"]
    suites = [s for s in dict.fromkeys(s for t in table for s in t["suites"])]
    head = (["policy", "draws"] + [f"{s} (mean, range)" for s in suites]
            + ["samples seen", "epochs", "training s", "inference ms / chunk (p50)"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for t in table:
        cells = [t["name"], str(len(t["draws"]))]
        for s in suites:
            v = t["suites"].get(s)
            if v is None:
                cells.append("")
                continue
            per = ", ".join(f"{d['successes']}/{d['episodes']}" for d in v["draws"] if d)
            cells.append(f"{100 * v['mean']:.0f} % ({100 * v['min']:.0f}-{100 * v['max']:.0f}; {per})")
        cells.append(f"{t['samples_seen']:,.0f}" if "samples_seen" in t else "")
        cells.append(f"{t['epochs']:.2f}" if "epochs" in t else "")
        cells.append(f"{t['train_s']:,.0f}" if "train_s" in t else "")
        cells.append(f"{t['infer_ms_p50']:.0f}" if "infer_ms_p50" in t else "")
        lines.append("| " + " | ".join(cells) + " |")
    if result["versus_better_peer"]:
        lines += ["", f"{result['reference']}'s best and worst draw against the better peer's best draw "
                      "(exact McNemar, discordant keys):", ""]
        for suite, v in result["versus_better_peer"].items():
            b, w = v["best"], v["worst"]
            lines.append(f"- {suite}, vs {v['peer']}: best draw {b['only_reference']} / {b['only_peer']}, "
                         f"p = {b['p_value']:.2g}; worst draw {w['only_reference']} / {w['only_peer']}, "
                         f"p = {w['p_value']:.2g}")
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
