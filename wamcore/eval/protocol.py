"""Validation and test splits (issue 39): held-out slot maps, validation placement sets, the
test keys and the ledger that counts a run's test evaluations.

- A :class:`SlotMap` names objects and the official slot each takes (``{"alphabet_soup_1":
  "butter_1"}``: the soup at the butter's state-0 spot, libero_object_swap's layout). A recording
  holds every declared map out (the placement sampler redraws a permutation that contains one,
  and the check step proves no recorded placement holds one); ``measured_by`` says which split
  then measures it: ``test`` (libero_object_swap) or ``val`` (a validation set with the target
  there).
- A :class:`ValSplit` is a set of fresh placements drawn from a declared distribution under a seed
  of its own: ``train`` layouts (the recording's distribution) or ``held_out`` ones (every trial
  holds one of the ``val`` maps). Its keys are never the official init states.
- The test keys are the official init states of the evaluation suites. A run evaluates them at
  a checkpoint declared before training, once: ``test_ledger.json`` beside the run counts every
  test evaluation; another one is an error without ``allow_test_reuse``.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import subprocess
from pathlib import Path
from typing import Any, Literal, Sequence

from pydantic import Field, NonNegativeInt, PositiveInt, model_serializer

from wamcore.errors import WamcoreError
from wamcore.io import atomic_write_json
from wamcore.specs import StrictModel

LEDGER_FILE = "test_ledger.json"
#: test evaluations a run may have without ``--allow-test-reuse``: one per draw
TEST_LIMIT = 1
PROVENANCE_FILE = "provenance.json"


class TestReuseError(WamcoreError, ValueError):
    """A test evaluation past the ledger's limit, asked for without ``--allow-test-reuse``."""

    __test__ = False  # not a pytest class


class SlotMap(StrictModel):
    """Objects and the official slot each takes (object -> the object whose state-0 spot it is)."""

    name: str = Field(pattern=r"^[a-z0-9_]+$")
    slots: dict[str, str] = Field(min_length=1)
    #: the split that measures this layout: ``test`` (an official suite has it) or ``val``
    measured_by: Literal["test", "val"]
    #: the task whose scene the names are of (None: every task of the size)
    task: NonNegativeInt | None = None

    @model_serializer(mode="wrap")
    def _drop_unset_task(self, handler):
        data = handler(self)  # left out when unset: sizes saved before the field compare equal
        if isinstance(data, dict) and data.get("task") is None:
            data.pop("task", None)
        return data

    def applies_to(self, task: int) -> bool:
        return self.task is None or self.task == int(task)


class ValSplit(StrictModel):
    """A validation set: ``trials`` fresh placements per task under placement seed ``seed``."""

    name: str = Field(pattern=r"^val[a-z0-9_]*$")
    seed: int = Field(ge=1000, description=">= 1000, like every placement seed; never the recording's")
    trials: PositiveInt = 20
    #: ``train``: the recording's own placement distribution (every held-out map excluded);
    #: ``held_out``: the same with every trial at one of the maps ``measured_by`` val
    layouts: Literal["train", "held_out"] = "train"


def check_protocol_fields(held_out: Sequence[SlotMap], val: Sequence[ValSplit], recording_seed: int) -> None:
    """What needs no simulator: unique names, seeds disjoint from the recording's and from each
    other, a ``held_out`` val set with a val map to hold. Raises ValueError naming the field."""
    names = [(m.name, m.task) for m in held_out]
    if len(set(names)) != len(names):
        raise ValueError(f"held_out: names {[m.name for m in held_out]} repeat (a name is unique per task)")
    splits = [v.name for v in val]
    if len(set(splits)) != len(splits):
        raise ValueError(f"val: names {splits} repeat")
    seeds = [v.seed for v in val]
    for i, v in enumerate(val):
        if v.seed == recording_seed:
            raise ValueError(f"val[{i}].seed: {v.seed} is the recording's placement seed (placement_seed + draw); a "
                             "validation set needs a seed stream of its own")
        if seeds.count(v.seed) > 1:
            raise ValueError(f"val[{i}].seed: {v.seed} is another validation set's seed too")
        if v.layouts == "held_out" and not any(m.measured_by == "val" for m in held_out):
            raise ValueError(f"val[{i}].layouts: 'held_out' needs a held_out map with measured_by 'val'")


# --------------------------------------------------------------------------- the check (simulator)


def check_splits(dataset_root, held_out: Sequence[SlotMap], val_specs: dict[str, Any], radius: float,
                 test_suites: Sequence[str] = ("libero_object", "libero_object_swap"),
                 mujoco_gl: str = "egl") -> dict[str, Any]:
    """The recording against the protocol, in the simulator (:func:`split_verdict` on the recorded
    placements, libero_object's state-0 slots, the test init states and each validation set's
    sampled layouts). ``val_specs``: split name -> its EvalSpec."""
    from wamcore.data.lerobot import LeRobotDataset
    from wamcore.eval.heldout import describe, official_spec
    from wamcore.eval.placements import recorded_placements

    rec = recorded_placements(LeRobotDataset(dataset_root))
    tasks = sorted({r["task"] for r in rec})
    tests = {(s, t): describe(official_spec(s, t), s, t, mujoco_gl)["poses"] for s in test_suites for t in tasks}
    # the slots are libero_object's state 0 (a test suite's first state, or sampled for it alone)
    slot_xy = {t: tests[("libero_object", t)][0] if ("libero_object", t) in tests else
               describe(official_spec("libero_object", t), "libero_object", t, mujoco_gl)["poses"][0] for t in tasks}
    val = {}
    for name, spec in val_specs.items():
        rows = [{"key": f"{name}/{t}/{i}", "task": t, "placement": p} for t in tasks
                for i, p in enumerate(describe(spec, spec.suites[0].name, t, mujoco_gl)["poses"])]
        val[name] = {"seed": spec.placements.seed, "layouts": rows,
                     "require": {t: list(spec.placements.for_task(t).require) for t in tasks}}
    return {"dataset": str(dataset_root), **split_verdict(rec, slot_xy, tests, val, held_out, radius)}


def split_verdict(rec: Sequence[dict[str, Any]], slot_xy: dict[int, dict[str, Sequence[float]]],
                  tests: dict[tuple[str, int], list[dict]], val: dict[str, dict[str, Any]],
                  held_out: Sequence[SlotMap], radius: float) -> dict[str, Any]:
    """No recorded placement holds a held-out map (every object it names within ``radius`` of its
    slot); no validation layout coincides (every object within the coincidence distance) with a
    recorded placement or a test init state; every validation layout holds one of its required
    maps. ``rec``: rows of ``recorded_placements``; ``slot_xy``: task -> official state-0 poses;
    ``tests``: (suite, task) -> init-state poses; ``val``: name -> {seed, layouts (rows), require
    (task -> maps)}.
    ``ok`` is true when nothing is found; ``problems`` name each finding."""
    from wamcore.eval.placements import at_slots, coincidences, distance

    problems: list[str] = []
    recorded_held_out = [{"key": r["key"], "held_out": m.name} for r in rec for m in held_out
                         if m.applies_to(r["task"]) and at_slots(r["placement"], m.slots, slot_xy[r["task"]], radius)]
    for row in recorded_held_out[:5]:
        problems.append(f"held_out {row['held_out']!r}: recorded in {row['key']}")
    tasks = sorted(slot_xy)
    by_task = {t: [r["placement"] for r in rec if r["task"] == t] for t in tasks}
    splits = {}
    for name, v in val.items():
        layouts, required = v["layouts"], v["require"]  # require: task -> the maps its layouts must hold
        vs_test = coincidences(layouts, tests)
        vs_rec = coincidences(layouts, {("recording", t): by_task[t] for t in tasks})
        missing = [x["key"] for x in layouts if required.get(x["task"]) and not any(
                   at_slots(x["placement"], m, slot_xy[x["task"]], radius) for m in required[x["task"]])]
        nearest = min((distance(x["placement"], p) for x in layouts for p in by_task.get(x["task"], [])), default=None)
        splits[name] = {"layouts": len(layouts), "seed": v["seed"], "coincide_with_test": vs_test,
                        "coincide_with_recording": vs_rec, "without_required_map": missing,
                        "min_distance_to_recording_m": None if nearest is None else round(nearest, 5)}
        for hit in vs_test[:3]:
            problems.append(f"val {name!r}: {hit['key']} coincides with test key {hit['eval_key']}")
        for hit in vs_rec[:3]:
            problems.append(f"val {name!r}: {hit['key']} coincides with the recording's {hit['eval_key']}")
        if missing:
            first = next(x["task"] for x in layouts if x["key"] == missing[0])
            problems.append(f"val {name!r}: {missing[:3]} hold none of placements.require {required[first]}")
    return {"episodes": len(rec), "slot_radius_m": radius, "recorded_held_out": recorded_held_out, "val": splits,
            "problems": problems, "ok": not problems}


# --------------------------------------------------------------------------- the test ledger


def read_ledger(run: str | Path) -> dict[str, Any]:
    """A run's test ledger (``{"limit": 1, "evaluations": []}`` before its first test evaluation)."""
    path = Path(run) / LEDGER_FILE
    if not path.is_file():
        return {"limit": TEST_LIMIT, "evaluations": []}
    try:
        data = json.loads(path.read_text())
        if not isinstance(data.get("evaluations"), list):
            raise ValueError("evaluations is not a list")
    except (OSError, ValueError, AttributeError) as exc:
        raise TestReuseError(f"{path}: unreadable ({exc}); it counts this run's test evaluations and is not "
                             "replaced") from exc
    return data


def check_test_allowed(run: str | Path, arm: str, step: int, allow_test_reuse: bool = False
                       ) -> dict[str, Any] | None:
    """Read-only: the unfinished entry of ``arm`` at ``step`` to resume (None: a new evaluation may
    start); past the limit without ``allow_test_reuse``, TestReuseError naming the ledger's field."""
    run = Path(run)
    ledger = read_ledger(run)
    entries = ledger["evaluations"]
    # a ledger that lost entries (deleted, rewritten) does not reset the count: every test folder counts
    folders = sorted(str(f.relative_to(run)) for f in run.glob("eval/test/*/[0-9][0-9]-step-*") if f.is_dir())
    unlisted = sorted(set(folders) - {e.get("folder") for e in entries})
    if unlisted:
        raise TestReuseError(f"{run / LEDGER_FILE}: evaluations: lists {len(entries)} test evaluation(s) but the run "
                             f"holds test folders it does not list: {unlisted}; the ledger is not rebuilt, nothing "
                             "was run or changed")
    for e in entries:
        if e.get("finished") is None and e.get("arm") == arm and e.get("step") == step:
            return e
    limit = TEST_LIMIT  # the code's, not the file's: an edited limit does not raise it
    if len(entries) >= limit and not allow_test_reuse:
        done = "; ".join(f"#{e['n']} {e['arm']} step {e['step']} ({e['folder']})" for e in entries)
        raise TestReuseError(f"{run / LEDGER_FILE}: evaluations: this run has had {len(entries)} test evaluation(s) "
                             f"of its limit {limit} ({done}); choices are made on val. Pass --allow-test-reuse to "
                             "evaluate test again (it is counted); nothing was run or changed")
    return None


def open_test_evaluation(run: str | Path, arm: str, step: int, allow_test_reuse: bool = False
                         ) -> tuple[dict[str, Any], Path]:
    """Count a test evaluation of ``arm`` at ``step`` in the ledger before it starts, and return
    its entry and results folder. An unfinished one of the same arm and step is resumed, not
    counted again. Past the limit, without ``allow_test_reuse``: TestReuseError, and nothing written."""
    run = Path(run)
    resumed = check_test_allowed(run, arm, step, allow_test_reuse)
    if resumed is not None:
        return resumed, run / resumed["folder"]
    entries = read_ledger(run)["evaluations"]
    n = len(entries) + 1
    folder = f"eval/test/{arm}/{n:02d}-step-{step:08d}"
    entry = {"n": n, "arm": arm, "step": step, "folder": folder, "allow_test_reuse": bool(allow_test_reuse),
             "started": provenance(), "finished": None, "results": None}
    atomic_write_json(run / LEDGER_FILE, {"limit": TEST_LIMIT, "evaluations": [*entries, entry]})
    return entry, run / folder


def close_test_evaluation(run: str | Path, n: int, summary: dict[str, Any]) -> dict[str, Any]:
    """Mark evaluation ``n`` finished with its per-suite successes."""
    run = Path(run)
    ledger = read_ledger(run)
    for e in ledger["evaluations"]:
        if e["n"] == n:
            e["finished"] = provenance()
            e["results"] = {s["suite"]: [s["successes"], s["episodes"]] for s in summary["suites"]}
    atomic_write_json(run / LEDGER_FILE, ledger)
    return ledger


def ledger_summary(run: str | Path) -> dict[str, Any]:
    ledger = read_ledger(run)
    return {"file": str(Path(run) / LEDGER_FILE), "test_evaluations": len(ledger["evaluations"]),
            "limit": ledger.get("limit", TEST_LIMIT),
            "evaluations": [{k: e.get(k) for k in ("n", "arm", "step", "folder", "allow_test_reuse", "results")}
                            | {"finished": e["finished"] is not None} for e in ledger["evaluations"]]}


def ledger_line(folder: str | Path) -> str | None:
    """The test ledger of the run a results folder belongs to (its nearest ancestor with one),
    as one line for a report; None where no run above it keeps one."""
    folder = Path(folder).resolve()
    for cand in [folder, *folder.parents][:8]:
        if (cand / LEDGER_FILE).is_file():
            got = ledger_summary(cand)
            where = os.path.relpath(cand / LEDGER_FILE, folder)  # relative: a committed report names no machine path
            return (f"test ledger of this run: {got['test_evaluations']} test evaluation(s), limit {got['limit']} "
                    f"({where})")
    return None


# --------------------------------------------------------------------------- provenance


def code_commit() -> tuple[str | None, bool | None]:
    """The commit of the wamcore checkout this runs from, and whether tracked files differ from it."""
    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=30, check=True).stdout.strip() != ""
        return sha or None, dirty
    except (OSError, subprocess.SubprocessError):
        return None, None  # an installed copy without its git history


def provenance() -> dict[str, Any]:
    """When, under what load and from which code a result is made (the results index reads it)."""
    sha, dirty = code_commit()
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = None
    return {"date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"), "load_avg": load,
            "cpus": os.cpu_count(), "code_commit": sha, "code_dirty": dirty}


def write_provenance(folder: str | Path, start: dict[str, Any], episodes_before: int) -> None:
    """``provenance.json`` of a results folder: the first start's and the last end's provenance.
    A rerun that evaluated nothing (``episodes_before`` is the folder's count now) leaves it as it is."""
    from wamcore.eval.results import read_records

    path = Path(folder) / PROVENANCE_FILE
    old = json.loads(path.read_text()) if path.is_file() else None
    if old is not None and len(read_records(folder)) == episodes_before:
        return
    atomic_write_json(path, {"start": (old or {}).get("start", start), "end": provenance(),
                             **({"resumed": True} if old is not None or episodes_before else {})})


def episodes_in(folder: str | Path) -> int:
    """Finished episodes a results folder holds (0 before its first)."""
    from wamcore.eval.results import read_records

    return len(read_records(folder)) if Path(folder).is_dir() else 0
