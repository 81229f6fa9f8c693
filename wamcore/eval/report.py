"""The rollout report: one self-contained static HTML page of a results folder.

``wamcore report RESULTS_DIR [--compare OTHER_DIR] --out DIR`` (and ``wamcore eval --report``)
writes ``DIR/index.html``: the summary per suite and task (computed from the episode records
by the same code as ``summary.json``), the paired comparison with the exact McNemar p when
``--compare`` is given, every episode as a row (key, outcome, steps, final-state digest)
filterable by outcome, and the episode videos inline where the folder has them. No server, no
CDN, no external file: styles, script and videos (base64) are inside the page.
"""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path
from typing import Any

from wamcore.eval.results import POLICY_FILE, ResultsError, key_of, read_records, read_spec, summarize
from wamcore.io import atomic_write_text

#: videos past this total are linked (copied beside the page) rather than embedded
EMBED_LIMIT_BYTES = 256 * 2**20

_CSS = """
body{font:14px/1.45 system-ui,-apple-system,"Segoe UI",sans-serif;margin:24px auto;max-width:1180px;padding:0 16px;
color:#1d2330;background:#fafbfc}
h1{font-size:22px;margin:0 0 4px}h2{font-size:17px;margin:28px 0 8px;border-bottom:1px solid #dde1e7;padding-bottom:4px}
.meta{color:#5b6472;margin:0 0 16px}.cards{display:flex;gap:12px;flex-wrap:wrap}
.card{background:#fff;border:1px solid #dde1e7;border-radius:8px;padding:10px 16px;min-width:150px}
.card b{display:block;font-size:22px}.card span{color:#5b6472}
table{border-collapse:collapse;background:#fff;border:1px solid #dde1e7;width:100%;margin:4px 0}
th,td{padding:5px 9px;border-bottom:1px solid #edf0f3;text-align:left;vertical-align:top}
th{background:#f2f4f7;font-weight:600}td.n{text-align:right;font-variant-numeric:tabular-nums}
tr.success td.outcome{color:#11772f;font-weight:600}tr.failure td.outcome{color:#b3261e;font-weight:600}
code{font-size:12px;color:#3b4352}.controls{margin:8px 0;display:flex;gap:8px;align-items:center}
video{max-width:320px;display:block}.holds{color:#11772f}.fails{color:#b3261e}
"""

_JS = """
(function(){
  var rows = Array.prototype.slice.call(document.querySelectorAll('#episodes tbody tr'));
  var select = document.getElementById('outcome');
  function apply(){
    var v = select.value, shown = 0;
    rows.forEach(function(r){ var on = v === 'all' || r.dataset.outcome === v; r.hidden = !on; if (on) shown++; });
    document.getElementById('shown').textContent = shown;
  }
  select.addEventListener('change', apply);
  apply();
})();
"""


def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def _rate_rows(rows: list[dict], first: list[str]) -> str:
    out = []
    for r in rows:
        cells = "".join(f"<td>{_e(r[k])}</td>" for k in first)
        out.append(f"<tr>{cells}<td class='n' data-count='successes'>{r['successes']}</td>"
                   f"<td class='n' data-count='episodes'>{r['episodes']}</td>"
                   f"<td class='n'>{_pct(r['success_rate'])}</td><td class='n'>{r['errors']}</td></tr>")
    return "".join(out)


def _compare_html(result: dict) -> str:
    head = ("<tr><th>group</th><th>paired episodes</th><th>A success</th><th>B success</th><th>diff (pp)</th>"
            "<th>only A</th><th>only B</th><th>exact McNemar p</th><th>retention</th></tr>")
    body = []
    for r in result["suites"] + [result["pooled"]]:
        ok = "holds" if r["retention_holds"] else "fails"
        body.append(f"<tr data-group='{_e(r['group'])}'><td>{_e(r['group'])}</td><td class='n'>{r['episodes']}</td>"
                    f"<td class='n'>{r['successes_a']} ({r['success_a_pct']:.1f} %)</td>"
                    f"<td class='n'>{r['successes_b']} ({r['success_b_pct']:.1f} %)</td>"
                    f"<td class='n'>{r['diff_pp']:+.1f}</td><td class='n'>{r['b_only_a']}</td>"
                    f"<td class='n'>{r['c_only_b']}</td><td class='n' data-p='{r['p_value']!r}'>{r['p_value']:.6g}</td>"
                    f"<td class='{ok}'>{ok}</td></tr>")
    note = "" if result.get("complete", True) else \
        f"<p class='fails'>Incomplete: {result['pooled']['episodes']} of {result['expected_episodes']} episodes paired.</p>"
    return (f"<h2>Paired comparison</h2><p class='meta'>A = <code>{_e(result['a'])}</code>, "
            f"B = <code>{_e(result['b'])}</code>; retention: B drops at most {result['max_drop_pp']:g} pp pooled.</p>"
            f"{note}<table id='compare'>{head}{''.join(body)}</table>")


def _videos(folder: Path, records: list[dict], out: Path) -> dict[tuple, str]:
    """Key -> the video's src: a data URI, or (past EMBED_LIMIT_BYTES in all) a copy beside the page."""
    import shutil

    from wamcore.eval.video import video_name

    found = {}
    for r in records:
        path = folder / "videos" / video_name(r["suite"], int(r["task"]), int(r["episode"]))
        if path.is_file():
            found[key_of(r)] = path
    total = sum(p.stat().st_size for p in found.values())
    src = {}
    for key, path in found.items():
        if total <= EMBED_LIMIT_BYTES:
            src[key] = "data:video/mp4;base64," + base64.b64encode(path.read_bytes()).decode()
        else:
            (out / "videos").mkdir(parents=True, exist_ok=True)
            shutil.copyfile(path, out / "videos" / path.name)
            src[key] = f"videos/{path.name}"
    return src


def build_report(results: str | Path, out: str | Path, compare: str | Path | None = None,
                 title: str | None = None) -> Path:
    """Write ``out/index.html`` for the results folder ``results``; returns its path.

    A folder without episode records is a ResultsError; so is a ``compare`` folder that does
    not pair with it (as ``wamcore compare`` refuses it)."""
    folder, out = Path(results), Path(out)
    if not folder.is_dir():
        raise ResultsError(f"{folder}: no such results folder")
    if not sorted(folder.glob("results*.jsonl")):
        raise ResultsError(f"{folder}: no results*.jsonl, nothing to report (run 'wamcore eval --out {folder}' first)")
    records = read_records(folder)
    if not records:
        raise ResultsError(f"{folder}: the results files hold no finished episode, nothing to report")
    spec = read_spec(folder)
    summary = summarize(records, spec)
    comparison = None
    if compare is not None:
        from wamcore.eval.stats import compare_folders

        comparison = compare_folders(folder, compare)
    policy = {}
    if (folder / POLICY_FILE).is_file():
        policy = json.loads((folder / POLICY_FILE).read_text())
    out.mkdir(parents=True, exist_ok=True)
    videos = _videos(folder, records, out)
    name = title or policy.get("name") or folder.name
    p = summary["pooled"]
    ordered = sorted(records, key=lambda r: ([s.name for s in spec.suites].index(r["suite"])
                                             if r["suite"] in [s.name for s in spec.suites] else 99, *key_of(r)[1:]))
    rows = []
    for r in ordered:
        key = key_of(r)
        ok = bool(r["success"])
        digest = str(r.get("state_sha256") or "")
        video = f"<video controls muted preload='metadata' src='{videos[key]}'></video>" if key in videos else ""
        video = f"<td>{video}</td>" if videos else ""  # no column when the folder has no videos
        err = f"<br><code>{_e(r['error'])}</code>" if r.get("error") else ""
        rows.append(f"<tr class='{'success' if ok else 'failure'}' data-outcome='{'success' if ok else 'failure'}' "
                    f"data-key='{_e('/'.join(map(str, key)))}'><td><code>{_e(key[0])}/{key[1]}/{key[2]}</code></td>"
                    f"<td class='outcome'>{'success' if ok else 'failure'}{err}</td>"
                    f"<td class='n'>{_e(r.get('steps', ''))}</td>"
                    f"<td><code title='{_e(digest)}'>{_e(digest[:16])}</code></td>{video}</tr>")
    complete = summary.get("complete")
    expected = summary.get("expected_episodes")
    from wamcore.eval.protocol import ledger_line

    ledger = ledger_line(folder)  # issue 39: how often the run it belongs to has been evaluated on test
    split = (f"; split <b>{_e(spec.split)}</b>" if spec.split else "") + (
        f"; <span id='ledger'>{_e(ledger)}</span>" if ledger else "")
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>{_e(name)}: LIBERO rollout report</title><style>{_CSS}</style></head>
<body>
<h1>{_e(name)}: LIBERO rollout report</h1>
<p class="meta">results <code>{_e(folder)}</code>; policy <code>{_e(policy.get('policy', policy.get('url', '?')))}</code>;
eval spec v{_e(getattr(spec, 'version', '?'))}, seed {_e(getattr(spec, 'seed', '?'))},
{_e(spec.trials_per_task)} trials per task{split}{'' if complete else f'; <b class="fails">incomplete: {len(records)} of {expected} episodes</b>'}</p>
<div class="cards" id="pooled">
<div class="card"><b data-count="successes">{p['successes']}</b><span>successes</span></div>
<div class="card"><b data-count="episodes">{p['episodes']}</b><span>episodes</span></div>
<div class="card"><b>{_pct(p['success_rate'])}</b><span>success rate</span></div>
<div class="card"><b data-count="failures">{p['episodes'] - p['successes']}</b><span>failures</span></div>
<div class="card"><b data-count="errors">{p['errors']}</b><span>errors (count as failures)</span></div>
</div>
<h2>Per suite</h2>
<table id="suites"><tr><th>suite</th><th>successes</th><th>episodes</th><th>success rate</th><th>errors</th></tr>
{_rate_rows(summary['suites'], ['suite'])}</table>
<h2>Per task</h2>
<table id="tasks"><tr><th>suite</th><th>task</th><th>name</th><th>successes</th><th>episodes</th><th>success rate</th>
<th>errors</th></tr>{_rate_rows(summary['tasks'], ['suite', 'task', 'task_name'])}</table>
{_compare_html(comparison) if comparison else ''}
<h2>Episodes</h2>
<div class="controls"><label for="outcome">show</label>
<select id="outcome"><option value="all">all</option><option value="success">successes</option>
<option value="failure">failures</option></select><span><span id="shown">{len(rows)}</span> of {len(rows)} episodes</span></div>
<table id="episodes"><thead><tr><th>key (suite/task/episode)</th><th>outcome</th><th>steps</th>
<th>final-state digest (SHA-256)</th>{'<th>video</th>' if videos else ''}</tr></thead><tbody>
{''.join(rows)}
</tbody></table>
<script>{_JS}</script>
</body></html>
"""
    path = out / "index.html"
    atomic_write_text(path, page)
    return path


__all__ = ["EMBED_LIMIT_BYTES", "build_report"]
