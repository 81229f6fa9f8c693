"""Exact McNemar p-values and the paired comparison, checked against independent computations."""

import json
from fractions import Fraction
from math import factorial

import pytest
from scipy.stats import binomtest

from wamcore.cli.main import main
from wamcore.eval.results import ResultsError, atomic_write_text
from wamcore.eval.spec import EvalSpec, SuiteSpec
from wamcore.eval.stats import compare_folders, compare_table, mcnemar_exact


def _p_fractions(b, c):
    # independent formula: binomial pmf via factorials in exact rationals, two tails summed
    n = b + c
    pmf = [Fraction(factorial(n), factorial(k) * factorial(n - k)) / 2**n for k in range(n + 1)]
    lo, hi = min(b, c), max(b, c)
    p = sum(pmf[: lo + 1]) + sum(pmf[hi:]) if lo != hi else Fraction(1)
    return float(min(Fraction(1), p))


@pytest.mark.parametrize("b,c", [(0, 0), (0, 1), (1, 0), (3, 3), (7, 3), (22, 14), (46, 35), (0, 12), (100, 71), (5, 60)])
def test_mcnemar_matches_scipy_and_fractions(b, c):
    p = mcnemar_exact(b, c)
    assert p == pytest.approx(_p_fractions(b, c), rel=1e-12, abs=1e-15)
    if b + c:
        assert p == pytest.approx(binomtest(min(b, c), b + c, 0.5).pvalue, rel=1e-9)


def test_paper_pooled_p_value():
    assert round(mcnemar_exact(46, 35), 4) == 0.2664


def test_negative_counts_rejected():
    with pytest.raises(ValueError, match="b=-1"):
        mcnemar_exact(-1, 3)


# Per-suite discordant counts consistent with appendix B (the paper gives rates, deltas and p;
# these (b, c) reproduce all of them and sum to the pooled 46 / 35).
PAPER = {  # suite: (successes 2B, successes 0.8B, b = only 2B, c = only 0.8B)
    "libero_10": (483, 475, 22, 14),
    "libero_object": (496, 497, 3, 4),
    "libero_goal": (484, 484, 14, 14),
    "libero_spatial": (497, 493, 7, 3),
}
PAPER_ROWS = {"libero_10": (96.6, 95.0, -1.6, 0.243), "libero_object": (99.2, 99.4, 0.2, 1.0),
              "libero_goal": (96.8, 96.8, 0.0, 1.0), "libero_spatial": (99.4, 98.6, -0.8, 0.344)}


def _spec():
    return EvalSpec(suites=tuple(SuiteSpec(name=s, max_steps=100) for s in PAPER), trials_per_task=50)


def _write_folder(path, spec, outcomes, extra_lines=()):
    path.mkdir()
    atomic_write_text(path / "eval_spec.json", spec.to_json())
    lines = [json.dumps({"suite": s, "task": t, "episode": e, "success": ok, "steps": 1, "error": None})
             for (s, t, e), ok in outcomes.items()]
    (path / "results.jsonl").write_text("\n".join(list(lines) + list(extra_lines)) + "\n")


def _paper_folders(tmp_path, spec=None):
    spec = spec or _spec()
    a, b = {}, {}
    for suite, (sa, sb, disc_b, disc_c) in PAPER.items():
        both = sa - disc_b
        assert both == sb - disc_c
        outcomes = [(1, 1)] * both + [(1, 0)] * disc_b + [(0, 1)] * disc_c
        outcomes += [(0, 0)] * (500 - len(outcomes))
        for i, (x, y) in enumerate(outcomes):
            key = (suite, i // 50, i % 50)
            a[key], b[key] = bool(x), bool(y)
    _write_folder(tmp_path / "a", spec, a)
    _write_folder(tmp_path / "b", spec, b)
    return tmp_path / "a", tmp_path / "b", a, b


def test_compare_reproduces_paper_tables(tmp_path):
    pa, pb, _, _ = _paper_folders(tmp_path)
    res = compare_folders(pa, pb)
    for row in res["suites"]:
        ra, rb, d, p = PAPER_ROWS[row["group"]]
        assert round(row["success_a_pct"], 1) == ra and round(row["success_b_pct"], 1) == rb
        assert round(row["diff_pp"], 1) == d
        assert round(row["p_value"], 3) == p
    pooled = res["pooled"]
    assert (pooled["successes_a"], pooled["successes_b"], pooled["episodes"]) == (1960, 1949, 2000)
    assert (pooled["b_only_a"], pooled["c_only_b"]) == (46, 35)
    assert round(pooled["diff_pp"], 2) == -0.55 and round(pooled["p_value"], 4) == 0.2664
    assert res["retention_holds"] is True
    assert compare_folders(pa, pb, max_drop_pp=0.5)["retention_holds"] is False


def test_compare_cli_table_json_and_out(tmp_path, capsys):
    pa, pb, _, _ = _paper_folders(tmp_path)
    assert main(["compare", str(pa), str(pb)]) == 0
    table = capsys.readouterr().out
    assert "pooled" in table and "0.2664" in table and "-0.55" in table and "holds" in table
    out = tmp_path / "cmp.json"
    assert main(["compare", str(pa), str(pb), "--json", "--out", str(out), "--max-drop", "0.5"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == json.loads(out.read_text())
    assert printed["retention_holds"] is False and printed["pooled"]["c_only_b"] == 35


def test_compare_unpaired_and_duplicated_keys_are_errors(tmp_path, capsys):
    spec = EvalSpec(suites=(SuiteSpec(name="libero_object", max_steps=10),), trials_per_task=2)
    _write_folder(tmp_path / "a", spec, {("libero_object", 0, 0): True, ("libero_object", 0, 1): False})
    _write_folder(tmp_path / "b", spec, {("libero_object", 0, 0): True, ("libero_object", 3, 1): False})
    with pytest.raises(ResultsError, match=r"only in .*a: \['libero_object/0/1'\].*only in .*b: \['libero_object/3/1'\]"):
        compare_folders(tmp_path / "a", tmp_path / "b")
    dup = json.dumps({"suite": "libero_object", "task": 0, "episode": 0, "success": False, "steps": 1})
    _write_folder(tmp_path / "c", spec, {("libero_object", 0, 0): True}, extra_lines=[dup])
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "c")]) == 2
    assert "duplicated episode keys: ['libero_object/0/0']" in capsys.readouterr().err


def test_compare_different_specs_names_fields(tmp_path):
    s1 = EvalSpec(suites=(SuiteSpec(name="libero_object", max_steps=10),), trials_per_task=2)
    s2 = EvalSpec(suites=(SuiteSpec(name="libero_object", max_steps=12),), trials_per_task=2, seed=0)
    _write_folder(tmp_path / "a", s1, {("libero_object", 0, 0): True})
    _write_folder(tmp_path / "b", s2, {("libero_object", 0, 0): True})
    with pytest.raises(ResultsError, match=r"\['seed', 'suites\[0\]\.max_steps'\]"):
        compare_folders(tmp_path / "a", tmp_path / "b")


def test_compare_pairs_folders_that_differ_only_in_rendering(tmp_path):
    """render_cameras changes what is rendered, not what is simulated: such folders pair, and the
    result says which field differed; any other difference with it is still an error."""
    s1 = EvalSpec(suites=(SuiteSpec(name="libero_object", max_steps=10),), trials_per_task=1)
    s2 = s1.model_copy(update={"render_cameras": False})
    keys = {("libero_object", t, 0): t % 2 == 0 for t in range(10)}
    _write_folder(tmp_path / "a", s1, keys)
    _write_folder(tmp_path / "b", s2, keys)
    res = compare_folders(tmp_path / "a", tmp_path / "b")
    assert res["ignored_spec_differences"] == ["render_cameras"] and res["pooled"]["episodes"] == 10
    assert "render_cameras" in compare_table(res)
    _write_folder(tmp_path / "c", s2.model_copy(update={"seed": 0}), keys)
    with pytest.raises(ResultsError, match=r"differing fields: \['seed'\]"):
        compare_folders(tmp_path / "a", tmp_path / "c")


def _one_task_folders(tmp_path, keys_a, keys_b, trials=3):
    tmp_path.mkdir()
    spec = EvalSpec(suites=(SuiteSpec(name="libero_object", tasks=(0,), max_steps=10),), trials_per_task=trials)
    _write_folder(tmp_path / "a", spec, {k: True for k in keys_a})
    _write_folder(tmp_path / "b", spec, {k: k[2] == 0 for k in keys_b})
    return tmp_path / "a", tmp_path / "b"


def test_compare_refuses_episodes_missing_from_both_or_outside_the_spec(tmp_path, capsys):
    spec_keys = [("libero_object", 0, e) for e in range(3)]
    # both lack the same episode: the pairs match, but the protocol is incomplete
    pa, pb = _one_task_folders(tmp_path / "m", spec_keys[:2], spec_keys[:2])
    with pytest.raises(ResultsError, match=r"1 of the eval spec's 3 episodes have no pair \(missing keys: "
                                           r"\['libero_object/0/2'\]\)"):
        compare_folders(pa, pb)
    assert main(["compare", str(pa), str(pb)]) == 2
    assert "missing keys: ['libero_object/0/2']" in capsys.readouterr().err
    res = compare_folders(pa, pb, allow_incomplete=True)
    assert res["complete"] is False and res["pooled"]["episodes"] == 2 and res["missing_keys"] == ["libero_object/0/2"]
    assert main(["compare", str(pa), str(pb), "--allow-incomplete"]) == 0
    out = capsys.readouterr()
    assert "WARNING: INCOMPLETE COMPARISON: 2 of 3 episodes" in out.err and "INCOMPLETE" in out.out
    # both hold keys outside the spec (a trial and a task it does not have)
    extra = [("libero_object", 0, 3), ("libero_object", 4, 0)]
    pa, pb = _one_task_folders(tmp_path / "x", spec_keys + extra, spec_keys + extra)
    with pytest.raises(ResultsError, match=r"2 episode keys are outside the eval spec \(extra keys: "
                                           r"\['libero_object/0/3', 'libero_object/4/0'\]\)"):
        compare_folders(pa, pb)
    res = compare_folders(pa, pb, allow_incomplete=True)
    assert res["pooled"]["episodes"] == 3 and res["extra_keys"] == ["libero_object/0/3", "libero_object/4/0"]
    # complete folders say so
    pa, pb = _one_task_folders(tmp_path / "c", spec_keys, spec_keys)
    res = compare_folders(pa, pb)
    assert res["complete"] is True and res["missing_keys"] == res["extra_keys"] == [] and res["pooled"]["episodes"] == 3


def test_compare_table_shows_how_small_a_tiny_p_is(tmp_path):
    """36 discordant pairs one way and 1 the other: p ~ 5.5e-10, which four decimals would print as 0.0000."""
    spec = EvalSpec(suites=(SuiteSpec(name="libero_object", tasks=(0,), max_steps=100),), trials_per_task=50)
    a = {("libero_object", 0, i): i < 37 for i in range(50)}
    b = {("libero_object", 0, i): i == 49 or i == 0 for i in range(50)}
    _write_folder(tmp_path / "a", spec, a)
    _write_folder(tmp_path / "b", spec, b)
    res = compare_folders(tmp_path / "a", tmp_path / "b")
    row = res["pooled"]
    assert (row["b_only_a"], row["c_only_b"]) == (36, 1)
    assert f"{row['p_value']:.1e}" == "5.5e-10" and "5.5e-10" in compare_table(res)
    assert "0.0000" not in compare_table(res)


def test_compare_suites_pairs_a_one_suite_run_with_a_two_suite_run(tmp_path, capsys):
    two = EvalSpec(suites=(SuiteSpec(name="libero_object", tasks=(0,), max_steps=10),
                           SuiteSpec(name="libero_object_swap", tasks=(0,), max_steps=10)), trials_per_task=4)
    one = two.model_copy(update={"suites": two.suites[:1]})
    a = {(s, 0, e): e < 2 for s in ("libero_object", "libero_object_swap") for e in range(4)}
    b = {("libero_object", 0, e): e >= 1 for e in range(4)}
    _write_folder(tmp_path / "a", two, a)
    _write_folder(tmp_path / "b", one, b)
    with pytest.raises(ResultsError, match=r"differing fields: \['suites'\]"):
        compare_folders(tmp_path / "a", tmp_path / "b")
    res = compare_folders(tmp_path / "a", tmp_path / "b", suites=["libero_object"])
    assert [r["group"] for r in res["suites"]] == ["libero_object"] and res["complete"]
    p = res["pooled"]
    assert (p["episodes"], p["successes_a"], p["successes_b"], p["b_only_a"], p["c_only_b"]) == (4, 2, 3, 1, 2)
    assert res["only_suites"] == ["libero_object"]
    with pytest.raises(ResultsError, match=r"--suites \['libero_object_swap'\] not in its eval spec"):
        compare_folders(tmp_path / "a", tmp_path / "b", suites=["libero_object_swap"])
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "b"), "--suites", "libero_object"]) == 0
    assert "libero_object " in capsys.readouterr().out
