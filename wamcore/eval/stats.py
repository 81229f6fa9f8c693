"""Paired comparison of two results folders: exact McNemar test and the retention criterion."""

from __future__ import annotations

from math import comb
from pathlib import Path
from typing import Any, Sequence

from wamcore.eval.results import ResultsError, key_of, key_str, read_records, read_spec
from wamcore.eval.spec import spec_differences


def _p_text(p: float) -> str:
    """Four decimals, or two significant digits below 1e-4 (a table of 0.0000 hides how small)."""
    return f"{p:.4f}" if p >= 1e-4 else f"{p:.1e}"


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value: binomial(b + c, 1/2), p = min(1, 2 P(X <= min(b, c)))."""
    if b < 0 or c < 0:
        raise ValueError(f"discordant counts must be >= 0, got b={b}, c={c}")
    n = b + c
    if n == 0:
        return 1.0
    tail = sum(comb(n, i) for i in range(min(b, c) + 1))
    # exact integer arithmetic until the one division
    return min(1.0, 2 * tail / 2**n)


def _row(name: str, pairs: list[tuple[bool, bool]], max_drop_pp: float) -> dict[str, Any]:
    n = len(pairs)
    sa = sum(a for a, _ in pairs)
    sb = sum(b for _, b in pairs)
    b = sum(1 for x, y in pairs if x and not y)  # only A succeeded
    c = sum(1 for x, y in pairs if y and not x)  # only B succeeded
    rate_a, rate_b = sa / n, sb / n
    diff = 100.0 * (rate_b - rate_a)
    return {
        "group": name,
        "episodes": n,
        "successes_a": sa,
        "successes_b": sb,
        "success_a_pct": 100.0 * rate_a,
        "success_b_pct": 100.0 * rate_b,
        "diff_pp": diff,
        "b_only_a": b,
        "c_only_b": c,
        "p_value": mcnemar_exact(b, c),
        "retention_holds": diff >= -max_drop_pp - 1e-9,
    }


def _listed(keys: list, limit: int = 20) -> str:
    names = [key_str(k) for k in keys[:limit]]
    return str(names) + (f" and {len(keys) - limit} more" if len(keys) > limit else "")


#: eval-spec fields that decide what is rendered, never what is simulated: rendering reads the
#: MuJoCo state and writes none (tests/learn/test_placements_sim.py checks final-state digests),
#: so a policy that reads no image may be evaluated without cameras and still pair; ``split`` only
#: names the keys (a test folder pairs with an older folder of the same official init states)
OUTCOME_NEUTRAL_FIELDS = ("render_cameras", "split")


def _only_suites(spec, names: Sequence[str], path: str | Path):
    have = [s.name for s in spec.suites]
    unknown = [n for n in names if n not in have]
    if unknown:
        raise ResultsError(f"{path}: --suites {unknown} not in its eval spec (it has {have})")
    return spec.model_copy(update={"suites": tuple(s for s in spec.suites if s.name in names)})


def compare_folders(path_a: str | Path, path_b: str | Path, max_drop_pp: float = 2.0,
                    allow_incomplete: bool = False, suites: Sequence[str] | None = None) -> dict[str, Any]:
    """Pair episodes by (suite, task, episode) and compare B against A (B's drop is checked).

    The pairs must be exactly the episodes of the eval spec: unpaired keys, spec keys missing
    from both folders and keys outside the spec are errors that name them. With
    ``allow_incomplete`` only the spec's keys present in both folders are compared, and the
    result says ``complete: false`` and lists what was left out. ``suites``: compare only these
    suites, each spec cut down to them first (a run of one suite pairs with a run of two).
    """
    from wamcore.eval.keys import all_keys
    from wamcore.eval.libero_env import resolve_tasks

    spec_a, spec_b = read_spec(path_a), read_spec(path_b)
    if suites:
        spec_a, spec_b = _only_suites(spec_a, suites, path_a), _only_suites(spec_b, suites, path_b)
    diff = spec_differences(spec_a.model_dump(mode="json"), spec_b.model_dump(mode="json"))
    neutral = [d for d in diff if d in OUTCOME_NEUTRAL_FIELDS]
    diff = [d for d in diff if d not in OUTCOME_NEUTRAL_FIELDS]
    if diff:
        raise ResultsError(f"{path_a} and {path_b} were evaluated with different eval specs; differing fields: {diff}")
    ra, rb = read_records(path_a), read_records(path_b)
    if suites:
        ra, rb = [r for r in ra if r["suite"] in suites], [r for r in rb if r["suite"] in suites]
    a = {key_of(r): r for r in ra}
    b = {key_of(r): r for r in rb}
    only_a, only_b = sorted(set(a) - set(b)), sorted(set(b) - set(a))
    if (only_a or only_b) and not allow_incomplete:
        raise ResultsError(
            "unpaired episode keys: "
            f"only in {path_a}: {[key_str(k) for k in only_a]}; only in {path_b}: {[key_str(k) for k in only_b]}"
        )
    expected = set(all_keys(spec_a, resolve_tasks(spec_a)))
    paired = set(a) & set(b)
    missing = sorted(expected - paired)
    extra = sorted((set(a) | set(b)) - expected)
    if (missing or extra) and not allow_incomplete:
        problems = []
        if missing:
            problems.append(f"{len(missing)} of the eval spec's {len(expected)} episodes have no pair "
                            f"(missing keys: {_listed(missing)})")
        if extra:
            problems.append(f"{len(extra)} episode keys are outside the eval spec (extra keys: {_listed(extra)})")
        raise ResultsError(f"{path_a} and {path_b} do not pair the complete eval spec: {'; '.join(problems)}. "
                           "Finish the runs (rerun 'wamcore eval' into the folders), or pass --allow-incomplete "
                           "to compare only the complete pairs")
    keys = sorted(paired & expected)
    if not keys:
        raise ResultsError(f"{path_a} and {path_b} hold no paired episodes of the eval spec")
    order = [s.name for s in spec_a.suites]
    rows = []
    for suite in order + sorted({k[0] for k in keys} - set(order)):
        pairs = [(bool(a[k]["success"]), bool(b[k]["success"])) for k in keys if k[0] == suite]
        if pairs:
            rows.append(_row(suite, pairs, max_drop_pp))
    pooled = _row("pooled", [(bool(a[k]["success"]), bool(b[k]["success"])) for k in keys], max_drop_pp)
    return {
        "a": str(path_a),
        "b": str(path_b),
        "max_drop_pp": max_drop_pp,
        "suites": rows,
        "pooled": pooled,
        "retention_holds": pooled["retention_holds"],
        "errors_a": sum(1 for r in ra if r.get("error")),
        "errors_b": sum(1 for r in rb if r.get("error")),
        "complete": not (missing or extra),
        "expected_episodes": len(expected),
        "missing_keys": [key_str(k) for k in missing],
        "extra_keys": [key_str(k) for k in extra],
        "ignored_spec_differences": neutral,
        "only_suites": list(suites) if suites else None,
    }


def incomplete_warning(result: dict[str, Any]) -> str:
    """The loud line for a comparison made with ``allow_incomplete`` on incomplete folders ('' if complete)."""
    if result.get("complete", True):
        return ""
    return (f"WARNING: INCOMPLETE COMPARISON: {result['pooled']['episodes']} of {result['expected_episodes']} "
            f"episodes of the eval spec paired; {len(result['missing_keys'])} missing, "
            f"{len(result['extra_keys'])} outside the spec left out. Not the paper's protocol.")


def compare_table(result: dict[str, Any]) -> str:
    header = ("group", "episodes", "A %", "B %", "diff pp", "b (A only)", "c (B only)", "p (McNemar)", "retention")
    table = [header]
    for r in result["suites"] + [result["pooled"]]:
        table.append((
            r["group"], str(r["episodes"]), f"{r['success_a_pct']:.2f}", f"{r['success_b_pct']:.2f}",
            f"{r['diff_pp']:+.2f}", str(r["b_only_a"]), str(r["c_only_b"]), _p_text(r["p_value"]),
            "holds" if r["retention_holds"] else "fails",
        ))
    widths = [max(len(row[i]) for row in table) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in table]
    lines.append(f"A = {result['a']}\nB = {result['b']}\nretention criterion: B drops at most "
                 f"{result['max_drop_pp']:g} pp pooled -> {'holds' if result['retention_holds'] else 'fails'}")
    if result.get("ignored_spec_differences"):
        lines.append(f"the eval specs differ only in {result['ignored_spec_differences']}, which change what is "
                     "rendered, not what is simulated")
    if incomplete_warning(result):
        lines.append(incomplete_warning(result))
    if result["errors_a"] or result["errors_b"]:
        lines.append(f"warning: episodes recorded as errors count as failures (A: {result['errors_a']}, "
                     f"B: {result['errors_b']})")
    return "\n".join(lines)
