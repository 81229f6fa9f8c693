"""Full draws of a protocol size side by side (``wamcore learn draws RUN...``): each draw's one test
evaluation against the nearest-placement replay of its own clean recording on the same keys
(exact McNemar, ``wamcore compare``'s), its validation sets at the test checkpoint, and the mean
and range over the draws. Read from the runs' files alone (docs/protocol.md)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

from wamcore.errors import WamcoreError


class DrawsError(WamcoreError, ValueError):
    """A run that is not a finished draw (no test evaluation, no replay baseline)."""


def _replay(run: Path) -> Path:
    for name in ("replay_nearest_clean", "replay_nearest"):  # the clean recording's is the fair one
        if (run / "eval" / "test" / name / "eval_spec.json").is_file():
            return run / "eval" / "test" / name
    raise DrawsError(f"{run / 'eval' / 'test'}: no replay_nearest_clean (or replay_nearest) folder; run the "
                     "recipe's baseline step")


def draw_row(run: str | Path, arm: str = "subgoal") -> dict[str, Any]:
    """One draw: its ledger count, its test evaluation of ``arm`` against its replay, its val sets."""
    from wamcore.eval.protocol import read_ledger
    from wamcore.eval.results import read_records
    from wamcore.eval.stats import compare_folders

    run = Path(run)
    recipe = json.loads((run / "recipe.json").read_text()) if (run / "recipe.json").is_file() else {}
    size = recipe.get("size") or {}
    ledger = read_ledger(run)["evaluations"]
    done = [e for e in ledger if e.get("arm") == arm and e.get("finished")]
    if not done:
        raise DrawsError(f"{run}: test_ledger.json has no finished test evaluation of the {arm} arm")
    test = run / done[0]["folder"]
    replay = _replay(run)
    cmp = compare_folders(replay, test)
    suites = {r["group"]: {"successes": r["successes_b"], "episodes": r["episodes"], "replay": r["successes_a"],
                           "only_policy": r["c_only_b"], "only_replay": r["b_only_a"], "p_value": r["p_value"]}
              for r in cmp["suites"]}
    val, val_replay = {}, {}
    step = done[0]["step"]

    def count(folder: Path) -> list[int]:
        recs = read_records(folder)
        return [sum(bool(r["success"]) for r in recs), len(recs)]

    for folder in sorted((run / "eval" / "val").glob(f"val*/{arm}/step-{step:08d}")):
        name = folder.parent.parent.name
        val[name] = count(folder)
        for replay_name in ("replay_nearest_clean", "replay_nearest"):  # the fair baseline on the same val keys
            if (run / "eval" / "val" / name / replay_name / "eval_spec.json").is_file():
                val_replay[name] = count(run / "eval" / "val" / name / replay_name)
                break
    return {"run": str(run), "draw": size.get("draw"), "test_evaluations": len(ledger), "test_folder": str(test),
            "step": step, "replay_folder": str(replay), "suites": suites, "val": val, "val_replay": val_replay}


def draws_table(runs: Sequence[str | Path], arm: str = "subgoal") -> dict[str, Any]:
    """Every draw's row, and per suite and val set the mean and range of the success rate."""
    rows = [draw_row(r, arm) for r in runs]
    summary: dict[str, Any] = {}
    for key in sorted({s for r in rows for s in r["suites"]}):
        rates = [r["suites"][key]["successes"] / r["suites"][key]["episodes"] for r in rows if key in r["suites"]]
        summary[f"test/{key}"] = _spread(rates)
    for key in sorted({v for r in rows for v in r["val"]}):
        rates = [r["val"][key][0] / r["val"][key][1] for r in rows if key in r["val"] and r["val"][key][1]]
        summary[key] = _spread(rates)
        replay = [r["val_replay"][key][0] / r["val_replay"][key][1] for r in rows
                  if key in r.get("val_replay", {}) and r["val_replay"][key][1]]
        if replay:
            summary[f"{key}/replay_nearest"] = _spread(replay)
    return {"arm": arm, "draws": rows, "summary": summary,
            "one_test_evaluation_each": all(r["test_evaluations"] == 1 for r in rows)}


def _spread(rates: list[float]) -> dict[str, Any]:
    return {"draws": len(rates), "mean": round(sum(rates) / len(rates), 4), "min": round(min(rates), 4),
            "max": round(max(rates), 4)}


def render_markdown(table: dict[str, Any]) -> str:
    suites = sorted({s for r in table["draws"] for s in r["suites"]})
    vals = sorted({v for r in table["draws"] for v in r["val"]})
    head = ["run", "draw", "test evaluations"] + [f"{s} (policy / replay, only policy / only replay, p)"
                                                  for s in suites] + vals
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in table["draws"]:
        cells = [f"`{r['run']}`", str(r["draw"]), str(r["test_evaluations"])]
        for s in suites:
            x = r["suites"].get(s)
            cells.append(f"{x['successes']}/{x['episodes']} / {x['replay']}/{x['episodes']}, {x['only_policy']} / "
                         f"{x['only_replay']}, p = {x['p_value']:.2g}" if x else "")
        cells += [(f"{r['val'][v][0]}/{r['val'][v][1]}" + (f" (replay {r['val_replay'][v][0]}/{r['val_replay'][v][1]})"
                                                           if v in r.get("val_replay", {}) else ""))
                  if v in r["val"] else "" for v in vals]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines += [f"- {k}: mean {100 * v['mean']:.1f} %, range {100 * v['min']:.0f}-{100 * v['max']:.0f} % over "
              f"{v['draws']} draws" for k, v in table["summary"].items()]
    lines.append(f"- one test evaluation per draw: {'yes' if table['one_test_evaluation_each'] else 'NO'}")
    return "\n".join(lines) + "\n"
