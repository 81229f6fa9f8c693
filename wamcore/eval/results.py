"""Results folders: ``eval_spec.json``, one or more ``results*.jsonl`` and the summaries.

Every finished episode is one JSON line, appended and fsynced at once, keyed by
(suite, task, episode). Shards write their own file; readers merge every file in the folder.
"""

from __future__ import annotations

import json
import math
import os
import statistics
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterable

from pydantic import ValidationError

from wamcore.errors import WamcoreError, describe_parse_error, invalid_message
from wamcore.eval.spec import EvalSpec, spec_differences

from wamcore.io import atomic_write_text  # noqa: F401  (re-exported)

SPEC_FILE = "eval_spec.json"
POLICY_FILE = "policy.json"
Key = tuple[str, int, int]


class ResultsError(WamcoreError, ValueError):
    """A results folder that is inconsistent (spec mismatch, duplicated or unpaired keys)."""


def key_of(rec: dict) -> Key:
    return (rec["suite"], int(rec["task"]), int(rec["episode"]))


def key_str(key: Key) -> str:
    return f"{key[0]}/{key[1]}/{key[2]}"


def results_file_name(shard: tuple[int, int] | None) -> str:
    return "results.jsonl" if shard is None else f"results.shard-{shard[0]}-of-{shard[1]}.jsonl"


def _check_json_match(path: Path, expected: dict, what: str, hint: str, ignore: tuple[str, ...] = ()) -> None:
    try:
        saved = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ResultsError(f"{path}: not valid JSON: {describe_parse_error(exc)}") from exc
    diff = [d for d in spec_differences(saved, expected) if d not in ignore]
    if diff:
        raise ResultsError(f"{path} holds a different {what}; differing fields: {diff}. {hint}")


def prepare_folder(out: Path, spec: EvalSpec, policy_info: dict[str, Any]) -> None:
    """Create ``out`` or check that what it holds was made with the same spec and policy."""
    out.mkdir(parents=True, exist_ok=True)
    spec_path, policy_path = out / SPEC_FILE, out / POLICY_FILE
    hint = "Use a new --out folder, or the spec/policy this folder was made with."
    expected = spec.model_dump(mode="json")
    if spec_path.exists():
        _check_json_match(spec_path, expected, "eval spec", hint)
    else:
        atomic_write_text(spec_path, spec.to_json())
    if policy_path.exists():
        _check_json_match(policy_path, policy_info, "policy", hint, ignore=("url",))  # a server may move
    else:
        atomic_write_text(policy_path, json.dumps(policy_info, indent=2, sort_keys=True))


def read_spec(folder: Path) -> EvalSpec:
    folder = Path(folder)
    path = (folder.parent if folder.is_file() else folder) / SPEC_FILE
    if not path.exists():
        raise ResultsError(f"{folder} has no {SPEC_FILE}: not a results folder written by 'wamcore eval'")
    try:
        return EvalSpec.model_validate_json(path.read_text())
    except ValidationError as exc:
        raise ResultsError(invalid_message(str(path), "eval spec", exc, EvalSpec)) from exc


def _complete_record(line: str) -> dict | None:
    """The record a line holds, or None if it is not one whole JSON object (a write cut short)."""
    try:
        rec = json.loads(line)
    except json.JSONDecodeError:
        return None
    return rec if isinstance(rec, dict) else None


def read_records(folder: Path, check_duplicates: bool = True) -> list[dict]:
    """All episode records of every results file in ``folder``.

    A last line cut short by a kill is ignored (its episode reruns); a last line that is a whole
    record without its newline counts (``ResultWriter`` keeps it). Duplicated keys are an error.
    """
    folder = Path(folder)
    if folder.is_file():
        files = [folder]
    else:
        files = sorted(folder.glob("results*.jsonl"))
    records: list[dict] = []
    for path in files:
        lines = path.read_text().split("\n")
        for i, line in enumerate(lines):
            if not line.strip():
                continue
            rec = _complete_record(line)
            if rec is None:
                if i == len(lines) - 1:  # torn final write, no newline yet
                    continue
                raise ResultsError(f"{path}:{i + 1}: not valid JSON (each line must be one episode record, a JSON object)")
            records.append(rec)
    if check_duplicates:
        seen: dict[Key, int] = defaultdict(int)
        for r in records:
            seen[key_of(r)] += 1
        dup = sorted(k for k, n in seen.items() if n > 1)
        if dup:
            raise ResultsError(f"{folder}: duplicated episode keys: {[key_str(k) for k in dup]}")
    return records


class ResultWriter:
    """Appends one line per finished episode, durably (flush + fsync).

    A last line without its newline is finished with one if it is a whole record (a kill
    between the record and its newline), and dropped if it was cut short (its episode reruns),
    exactly as ``read_records`` counts them.
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        if self.path.exists():
            data = self.path.read_bytes()
            if data and not data.endswith(b"\n"):
                start = data.rfind(b"\n") + 1
                with open(self.path, "r+b") as f:
                    if _complete_record(data[start:].decode("utf-8", errors="replace")) is not None:
                        f.seek(len(data))
                        f.write(b"\n")
                    else:
                        f.truncate(start)
                    f.flush()
                    os.fsync(f.fileno())
        self._f = open(self.path, "a")

    def append(self, record: dict) -> None:
        self._f.write(json.dumps(record, sort_keys=True) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        self._f.close()


# --------------------------------------------------------------------------- summaries


def _rate(rows: Iterable[dict]) -> dict[str, Any]:
    rows = list(rows)
    n = len(rows)
    s = sum(1 for r in rows if r["success"])
    e = sum(1 for r in rows if r.get("error"))
    return {"episodes": n, "successes": s, "errors": e, "success_rate": (s / n if n else None)}


def summarize(records: list[dict], spec: EvalSpec | None = None) -> dict[str, Any]:
    """Per task, per suite and pooled success rates (errors count as failures)."""
    by_suite: dict[str, list[dict]] = defaultdict(list)
    by_task: dict[tuple[str, int], list[dict]] = defaultdict(list)
    for r in records:
        by_suite[r["suite"]].append(r)
        by_task[(r["suite"], int(r["task"]))].append(r)
    order = [s.name for s in spec.suites] if spec else sorted(by_suite)
    order += sorted(set(by_suite) - set(order))
    tasks = []
    for (suite, task), rows in sorted(by_task.items(), key=lambda kv: (order.index(kv[0][0]), kv[0][1])):
        tasks.append({"suite": suite, "task": task, "task_name": rows[0].get("task_name", ""), **_rate(rows)})
    out: dict[str, Any] = {
        "tasks": tasks,
        "suites": [{"suite": s, **_rate(by_suite[s])} for s in order if s in by_suite],
        "pooled": _rate(records),
    }
    if spec is not None:
        from wamcore.eval.keys import expected_keys_count

        out["expected_episodes"] = expected_keys_count(spec)
    out["complete"] = out.get("expected_episodes") == len(records) if spec is not None else None
    grasp = grasp_summary(records)
    if grasp is not None:
        out["grasp"] = grasp
    told = instruction_summary(records)
    if told is not None:
        out["instruction"] = told
    return out


def instruction_summary(records: list[dict]) -> dict[str, Any] | None:
    """What the instruction told against what was lifted (each record's ``told_objects``,
    ``goal_objects``, ``lifted``): adherence is a told object lifted; where the instruction named
    another object than the goal's (a language control), lifting the goal's object is collapse.
    None when no record says."""
    rows = [r for r in records if isinstance(r.get("told_objects"), list)]
    if not rows:
        return None

    def lifted(r, names):
        return bool(set(r.get("lifted") or ()) & set(names))

    other = [r for r in rows if r["told_objects"] and not set(r["told_objects"]) & set(r.get("goal_objects") or ())]
    named = [r for r in rows if r["told_objects"]]
    return {"episodes": len(rows), "told_nothing": len(rows) - len(named), "told_another_object": len(other),
            "told_lifted": sum(lifted(r, r["told_objects"]) for r in named),
            "goal_lifted_when_told_another": sum(lifted(r, r.get("goal_objects") or ()) for r in other),
            "told_lifted_when_told_another": sum(lifted(r, r["told_objects"]) for r in other)}


#: a first close with the gripper this near the goal object in x-y (m) counts as over it: the
#: scripted demonstrator closes within about 6 mm, the goal objects are 4-7 cm across
GRASP_RADIUS = 0.02


def grasp_summary(records: list[dict]) -> dict[str, Any] | None:
    """Where the gripper first closed against the goal object (each record's ``approach``): how
    many episodes never closed, closed over the object (within ``GRASP_RADIUS`` in x-y) or beside
    it, and the median x-y and z offsets of the first close; and how many came within
    ``GRASP_RADIUS`` of it at any step (``reached_object``: a heading failure never does). None
    when no record says."""
    rows = [r["approach"] for r in records if isinstance(r.get("approach"), dict)]
    if not rows:
        return None
    closed = [a["close_offset_m"] for a in rows if a.get("close_offset_m") is not None]
    reached = sum(1 for a in rows if a.get("min_xy_m") is not None and a["min_xy_m"] < GRASP_RADIUS)
    xy = [math.hypot(o[0], o[1]) for o in closed]
    z = [float(o[2]) for o in closed]
    return {"episodes": len(rows), "reached_object": reached, "never_closed": len(rows) - len(closed),
            "closed_over_object": sum(d < GRASP_RADIUS for d in xy), "closed_beside": sum(d >= GRASP_RADIUS for d in xy),
            "median_close_xy_m": round(statistics.median(xy), 4) if xy else None,
            "median_close_z_m": round(statistics.median(z), 4) if z else None, "radius_m": GRASP_RADIUS}


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.2f}"


def summary_markdown(summary: dict[str, Any]) -> str:
    lines = ["# LIBERO evaluation summary", ""]
    p = summary["pooled"]
    lines.append(
        f"Pooled: **{_pct(p['success_rate'])} %** ({p['successes']}/{p['episodes']}, {p['errors']} errors)"
        + (f"; {summary['expected_episodes']} episodes expected" if "expected_episodes" in summary else "")
    )
    lines += ["", "| suite | success % | successes | episodes | errors |", "|---|---:|---:|---:|---:|"]
    for s in summary["suites"]:
        lines.append(f"| {s['suite']} | {_pct(s['success_rate'])} | {s['successes']} | {s['episodes']} | {s['errors']} |")
    lines += ["", "| suite | task | name | success % | successes | episodes | errors |", "|---|---:|---|---:|---:|---:|---:|"]
    for t in summary["tasks"]:
        lines.append(
            f"| {t['suite']} | {t['task']} | {t['task_name']} | {_pct(t['success_rate'])} | {t['successes']} | "
            f"{t['episodes']} | {t['errors']} |"
        )
    g = summary.get("grasp")
    if g:
        lines += ["", f"The gripper against the goal object ({g['episodes']} episodes): within "
                  f"{100 * g['radius_m']:.0f} cm of it in x-y at some step in {g['reached_object']}. First close: "
                  f"{g['closed_over_object']} over it (within {100 * g['radius_m']:.0f} cm), "
                  f"{g['closed_beside']} beside it, {g['never_closed']} never closed; median offset "
                  f"x-y {_cm(g['median_close_xy_m'])}, z {_cm(g['median_close_z_m'])}"]
    t = summary.get("instruction")
    if t:
        named = t["episodes"] - t["told_nothing"]
        lines += ["", f"What the instruction told ({t['episodes']} episodes): a told object lifted in "
                  f"{t['told_lifted']} of the {named} that named one"
                  + (f"; told another object than the goal's in {t['told_another_object']}: the told one lifted in "
                     f"{t['told_lifted_when_told_another']}, the goal's in {t['goal_lifted_when_told_another']}"
                     if t["told_another_object"] else "")
                  + (f"; told nothing in {t['told_nothing']}" if t["told_nothing"] else "")]
    return "\n".join(lines) + "\n"


def _cm(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f} cm"


def write_summary(folder: Path) -> dict[str, Any]:
    """(Re)write ``summary.json`` and ``summary.md`` from every results file in ``folder``."""
    folder = Path(folder)
    spec = read_spec(folder)
    summary = summarize(read_records(folder), spec)
    atomic_write_text(folder / "summary.json", json.dumps(summary, indent=2) + "\n")
    atomic_write_text(folder / "summary.md", summary_markdown(summary))
    return summary
