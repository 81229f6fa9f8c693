"""The rollout report in a real headless browser (Debian's Chromium, driven over the DevTools
protocol): no console errors, the counts shown are the summary's, the failure filter shows
exactly the failed episodes, a video element plays. Built from the committed results of the
learn recipe (100 episodes) and, for the video, a copy of them with episode videos written by
the evaluation's own video writer."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from wamcore.cli.main import main
from wamcore.eval.chromium import Chromium, find_chromium
from wamcore.eval.report import build_report
from wamcore.eval.results import key_of, key_str, read_records

ROOT = Path(__file__).resolve().parents[2]
LEARN = ROOT / "results" / "learn" / "a40" / "eval"
SUBGOAL, ABLATED = LEARN / "subgoal" / "step-00003000", LEARN / "no_subgoal" / "step-00003000"

needs_chromium = pytest.mark.skipif(find_chromium() is None, reason="scripts/setup.sh installs Debian's chromium")

SHOWN_KEYS = "Array.from(document.querySelectorAll('#episodes tbody tr')).filter(r => !r.hidden).map(r => r.dataset.key)"


def _select(browser, value: str) -> list[str]:
    browser.evaluate(f"(() => {{ const s = document.getElementById('outcome'); s.value = {json.dumps(value)}; "
                     "s.dispatchEvent(new Event('change')); })()")
    return browser.evaluate(SHOWN_KEYS)


@pytest.fixture(scope="module")
def browser():
    if find_chromium() is None:
        pytest.skip("scripts/setup.sh installs Debian's chromium")
    with Chromium() as b:
        yield b


@needs_chromium
def test_the_learn_report_shows_the_summary_and_filters_by_outcome(browser, tmp_path):
    page = build_report(SUBGOAL, tmp_path / "report", compare=ABLATED)
    browser.open(page)
    assert browser.errors == []
    summary = json.loads((SUBGOAL / "summary.json").read_text())
    pooled = browser.evaluate("Object.fromEntries(Array.from(document.querySelectorAll('#pooled [data-count]'))"
                              ".map(e => [e.dataset.count, Number(e.textContent)]))")
    p = summary["pooled"]
    assert pooled == {"successes": p["successes"], "episodes": p["episodes"], "errors": p["errors"],
                      "failures": p["episodes"] - p["successes"]}
    suites = browser.evaluate("Array.from(document.querySelectorAll('#suites tr')).slice(1).map(r => "
                              "[r.cells[0].textContent, Number(r.cells[1].textContent), Number(r.cells[2].textContent)])")
    assert suites == [[s["suite"], s["successes"], s["episodes"]] for s in summary["suites"]]
    tasks = browser.evaluate("Array.from(document.querySelectorAll('#tasks tr')).slice(1).map(r => "
                             "Number(r.cells[3].textContent))")
    assert tasks == [t["successes"] for t in summary["tasks"]]

    records = read_records(SUBGOAL)
    failed = sorted(key_str(key_of(r)) for r in records if not r["success"])
    succeeded = sorted(key_str(key_of(r)) for r in records if r["success"])
    assert sorted(_select(browser, "failure")) == failed and len(failed) == 98
    assert browser.evaluate("Number(document.getElementById('shown').textContent)") == len(failed)
    assert sorted(_select(browser, "success")) == succeeded
    assert len(_select(browser, "all")) == len(records)

    pooled_p = browser.evaluate("document.querySelector('#compare tr[data-group=pooled] [data-p]').dataset.p")
    from wamcore.eval.stats import compare_folders

    assert float(pooled_p) == compare_folders(SUBGOAL, ABLATED)["pooled"]["p_value"]
    assert browser.errors == []


@needs_chromium
def test_an_episode_video_plays_inline(browser, tmp_path):
    from wamcore.eval.video import video_name, write_mp4

    folder = tmp_path / "results"
    shutil.copytree(SUBGOAL, folder)
    rec = read_records(folder)[10]  # a success
    frames = [np.full((64, 128, 3), (8 * i) % 256, np.uint8) for i in range(30)]
    write_mp4(folder / "videos" / video_name(rec["suite"], rec["task"], rec["episode"]), frames, fps=10)
    page = build_report(folder, tmp_path / "report")
    assert "http" not in page.read_text().split("<body>")[1].split("data:video")[0]  # nothing fetched from elsewhere
    browser.open(page)
    state = browser.evaluate(
        "(async () => { const v = document.querySelector('video'); v.muted = true; await v.play(); "
        "await new Promise(r => setTimeout(r, 800)); return {t: v.currentTime, paused: v.paused, "
        "error: v.error && v.error.code, w: v.videoWidth, key: v.closest('tr').dataset.key}; })()",
        await_promise=True)
    assert state["error"] is None and state["t"] > 0 and state["w"] == 128, state
    assert state["key"] == key_str(key_of(rec))
    assert browser.errors == []


def _refused(capsys, argv, *names):
    rc = main(argv)
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error: "), err
    for n in names:
        assert n in lines[0], err


def test_a_folder_without_results_is_one_error_line(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    _refused(capsys, ["report", str(tmp_path / "empty"), "--out", str(tmp_path / "r")], "no results")
    _refused(capsys, ["report", str(tmp_path / "missing"), "--out", str(tmp_path / "r")], "no such results folder")
    (tmp_path / "blank").mkdir()
    (tmp_path / "blank" / "results.jsonl").write_text("")
    _refused(capsys, ["report", str(tmp_path / "blank"), "--out", str(tmp_path / "r")], "no finished episode")
    assert not (tmp_path / "r").exists()


def test_the_report_command_writes_one_page(tmp_path, capsys):
    assert main(["report", str(SUBGOAL), "--out", str(tmp_path / "r")]) == 0
    assert "report: " in capsys.readouterr().out
    text = (tmp_path / "r" / "index.html").read_text()
    assert text.count("<tr class='failure'") == 98 and text.count("<tr class='success'") == 2
    assert "<link" not in text and "src='http" not in text and '<script src' not in text


@needs_chromium
def test_eval_report_end_to_end_with_a_keyed_server(browser, tmp_path, capsys):
    """A real closed-loop run: a keyed policy server, `wamcore eval --policy-url --api-key-file
    --set ... --video --report`, and the page it writes, in the browser."""
    from wamcore.eval.policies import ZeroPolicy
    from wamcore.eval.spec import EvalSpec, SuiteSpec
    from wamcore.serve import PolicyServer

    spec = EvalSpec(suites=(SuiteSpec(name="libero_object", tasks=(0,), max_steps=8),), trials_per_task=1,
                    render_size=64, policy_image_size=64, hard_reset=False)
    (tmp_path / "spec.json").write_text(spec.to_json())
    (tmp_path / "key").write_text("s3cret")
    server = PolicyServer(ZeroPolicy(horizon=8), port=0, api_key="s3cret").start()
    out = tmp_path / "out"
    try:
        assert main(["eval", "--policy-url", server.url, "--api-key-file", str(tmp_path / "key"),
                     "--spec", str(tmp_path / "spec.json"), "--set", "trials_per_task=2", "--out", str(out),
                     "--video", "--report", "--no-progress"]) == 0
    finally:
        server.stop()
    assert f"report: {out / 'report' / 'index.html'}" in capsys.readouterr().out
    assert json.loads((out / "eval_spec.json").read_text())["trials_per_task"] == 2  # the merged spec is saved
    browser.open(out / "report" / "index.html")
    assert browser.errors == []
    assert browser.evaluate("Number(document.querySelector('#pooled [data-count=episodes]').textContent)") == 2
    assert sorted(_select(browser, "failure")) == ["libero_object/0/0", "libero_object/0/1"]  # the zero policy
    state = browser.evaluate(
        "(async () => { const v = document.querySelector('video'); await v.play(); "
        "await new Promise(r => setTimeout(r, 300)); return {t: v.currentTime, error: v.error && v.error.code}; })()",
        await_promise=True)
    assert state["error"] is None and state["t"] > 0, state
