"""The generated index of the committed results (``wamcore learn index results/learn``): one row
per results folder, read from its files alone, written as ``INDEX.md`` and ``INDEX.json``.

Columns: the folder, the policy it evaluated, what its run's size differs in from the default
size, the split and keys, the successes per suite, the run's test-ledger count, and when, under
what load and from which code it was made (``provenance.json`` where the recipe wrote one; for
older folders the commit that added them, and "not recorded" for the load).
"""

from __future__ import annotations

import json
import subprocess
from collections import Counter
from pathlib import Path
from typing import Any

from wamcore.io import atomic_write_json, atomic_write_text

INDEX_MD, INDEX_JSON = "INDEX.md", "INDEX.json"


def result_folders(root: Path) -> list[Path]:
    """Every folder under ``root`` with an eval spec and episode records, sorted."""
    return sorted({p.parent for p in root.rglob("eval_spec.json") if any(p.parent.glob("results*.jsonl"))})


def _run_root(folder: Path, root: Path) -> Path | None:
    """The nearest folder at or above ``folder`` (inside ``root``) that records a recipe run."""
    for cand in [folder, *folder.parents]:
        if (cand / "recipe.json").is_file() or (cand / "size.json").is_file():
            return cand
        if cand == root:
            return None
    return None


def _size_of(run: Path) -> tuple[dict[str, Any] | None, list[str]]:
    if (run / "recipe.json").is_file():
        recipe = json.loads((run / "recipe.json").read_text())
        return recipe.get("size"), list(recipe.get("overrides") or [])
    return json.loads((run / "size.json").read_text()), []


def differs_from_default(run: Path | None) -> str:
    """The size fields (and ``--set`` items) a run differs in from the default size, or why not known."""
    from wamcore.learn.recipe import DEFAULT_SIZE, EVAL_ONLY_SIZE_FIELDS, SIZES, RecipeSize

    if run is None:
        return "no recipe.json (not a recipe run)"
    raw, overrides = _size_of(run)
    if raw is None:
        return "recipe.json has no size"
    default = SIZES[DEFAULT_SIZE].model_dump(mode="json")
    try:  # fields added since it ran take their defaults, which keep the old behaviour
        size = RecipeSize.model_validate(raw).model_dump(mode="json")
    except ValueError:
        size = raw
    def short(v):
        text = json.dumps(v, separators=(",", ":"))
        return text if len(text) <= 28 else text[:25] + "..."

    diff = [f"{k}={short(size.get(k))}" for k in sorted(set(size) | set(default))
            if k not in EVAL_ONLY_SIZE_FIELDS and size.get(k) != default.get(k)]
    diff += [f"--set {o}" for o in overrides]
    names = [n for n, s in SIZES.items() if s.model_dump(mode="json") == size and not overrides]
    if not diff:
        return f"the default ({DEFAULT_SIZE})"
    return (f"= size {names[0]}: " if names else "") + "; ".join(diff)


def _split(spec) -> str:
    if spec.split is not None:
        return spec.split
    if spec.placements is None:
        return "test keys (official init states; no split recorded)"
    return f"placements seed {spec.placements.seed} (no split recorded)"


def _git_added(root: Path) -> dict[str, tuple[str, str]]:
    """Path (relative to the repository) -> (short commit, date) of the commit that first added it."""
    try:
        top = subprocess.run(["git", "-C", str(root), "rev-parse", "--show-toplevel"], capture_output=True,
                             text=True, timeout=30, check=True).stdout.strip()
        log = subprocess.run(["git", "-C", top, "log", "--diff-filter=A", "--name-only", "--format=%x00%h %cs",
                              "--", str(root.resolve().relative_to(Path(top).resolve()))],
                             capture_output=True, text=True, timeout=120, check=True).stdout
    except (OSError, subprocess.SubprocessError, ValueError):
        return {}
    added: dict[str, tuple[str, str]] = {}
    for block in log.split("\x00")[1:]:
        lines = block.strip("\n").split("\n")
        sha, date = lines[0].split(" ", 1)
        for name in lines[1:]:
            if name.strip():
                added[str(Path(top) / name.strip())] = (sha, date)  # newest first: the oldest add wins
    return added


def index_rows(root: str | Path) -> list[dict[str, Any]]:
    from wamcore.eval.protocol import LEDGER_FILE, PROVENANCE_FILE, read_ledger
    from wamcore.eval.results import read_records, read_spec

    root = Path(root)
    folders = result_folders(root)
    added = _git_added(root)
    specs = {f: read_spec(f) for f in folders}
    policies = {f: json.loads((f / "policy.json").read_text()) if (f / "policy.json").is_file() else {}
                for f in folders}
    runs = {f: _run_root(f, root) for f in folders}

    def is_replay(f):
        return str(policies[f].get("name", "")).startswith("replay") or str(policies[f].get("policy", "")).startswith(
            "replay")

    rows = []
    for f in folders:
        spec, records, run = specs[f], read_records(f), runs[f]
        suites = Counter(r["suite"] for r in records)
        wins = Counter(r["suite"] for r in records if r["success"])
        tasks = sorted({(r["suite"], int(r["task"])) for r in records})
        if run is not None and (run / LEDGER_FILE).is_file():
            ledger = read_ledger(run)
            ledger_cell = f"{len(ledger['evaluations'])} (limit {ledger.get('limit')})"
        elif run is not None:
            on_test = sum(1 for g in folders if runs[g] == run and specs[g].placements is None and not is_replay(g))
            ledger_cell = f"no ledger ({on_test} policy evaluations of this run on the official keys)"
        else:
            ledger_cell = "no ledger"
        prov = f / PROVENANCE_FILE
        if prov.is_file():
            p = json.loads(prov.read_text())
            start = p.get("start", {})
            date = start.get("date", "")
            load = "-".join(str(x[0]) for x in (start.get("load_avg"), p.get("end", {}).get("load_avg")) if x)
            commit = (start.get("code_commit") or "?")[:7] + (" (dirty)" if start.get("code_dirty") else "")
        else:
            first = min((added[str(g.resolve())] for g in f.glob("results*.jsonl") if str(g.resolve()) in added),
                        key=lambda x: x[1], default=None)
            date = f"committed {first[1]}" if first else "uncommitted"
            load = "not recorded"
            commit = f"added in {first[0]}" if first else "-"
        name = policies[f].get("name", "-")
        pol = str(policies[f].get("policy", ""))
        rows.append({
            "folder": str(f.relative_to(root)), "run": str(run.relative_to(root)) if run else None,
            "policy": f"{name} {Path(pol).name}".strip() if pol and not pol.startswith("replay") else name,
            "differs_from_default": differs_from_default(run), "split": _split(spec),
            "keys": ", ".join(f"{s}/{t}" for s, t in tasks) + f" x{spec.trials_per_task}",
            "success": {s: [wins[s], n] for s, n in suites.items()}, "test_ledger": ledger_cell,
            "date": date, "machine_load": load, "code_commit": commit})
    return rows


def _md_cell(x: str) -> str:
    return str(x).replace("|", "\\|").replace("\n", " ")


def render_markdown(rows: list[dict[str, Any]], root_name: str) -> str:
    lines = [f"# Index of {root_name}", "",
             f"Generated by `wamcore learn index {root_name}` from the files of each results folder; do not edit "
             "(a test regenerates it). Success is successes/episodes per suite. Test ledger: the run's "
             "`test_ledger.json` count; older runs have none, and the count of their policy evaluations on the "
             "official init states (the test keys) is given instead. Date, load and commit come from the "
             "folder's `provenance.json` where the recipe wrote one (load average at start-end); otherwise the "
             "commit that added the folder.", "",
             "| folder | policy | differs from the default | split | keys | success | test ledger | date | "
             "machine load | code commit |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ok = ", ".join(f"{s} {k}/{n}" for s, (k, n) in r["success"].items())
        lines.append("| " + " | ".join(_md_cell(x) for x in (
            f"`{r['folder']}`", r["policy"], r["differs_from_default"], r["split"], r["keys"], ok, r["test_ledger"],
            r["date"], r["machine_load"], r["code_commit"])) + " |")
    return "\n".join(lines) + "\n"


def write_index(root: str | Path) -> dict[str, Any]:
    """Write ``INDEX.md`` and ``INDEX.json`` into ``root`` (atomically); returns where and how many rows."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"{root}: not a folder of results")
    rows = index_rows(root)
    name = f"{root.resolve().parent.name}/{root.resolve().name}"  # results/learn, wherever it is called from
    atomic_write_json(root / INDEX_JSON, {"generated_by": f"wamcore learn index {name}", "rows": rows})
    atomic_write_text(root / INDEX_MD, render_markdown(rows, name))
    return {"markdown": str(root / INDEX_MD), "json": str(root / INDEX_JSON), "rows": len(rows)}
