"""``wamcore report RESULTS_DIR [--compare OTHER] --out DIR``: the rollout report as one HTML page."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("report", help="a self-contained HTML page of a results folder (summary, episodes, videos)")
    p.add_argument("results", help="results folder written by 'wamcore eval'")
    p.add_argument("--compare", metavar="OTHER_DIR", help="pair with this results folder, as 'wamcore compare RESULTS OTHER_DIR' does (exact McNemar p)")
    p.add_argument("--out", required=True, help="folder for index.html")
    p.add_argument("--title", help="page title (default: the policy's name)")
    p.add_argument("--screenshot", metavar="PNG", help="also screenshot the page in headless Chromium")
    p.set_defaults(func=run)


def run(args) -> int:
    import logging

    from wamcore.errors import UsageError
    from wamcore.eval.report import build_report

    try:
        page = build_report(args.results, args.out, compare=args.compare, title=args.title)
    except OSError as exc:  # an --out it cannot write
        raise UsageError(f"--out {args.out}: {exc}") from exc
    print(f"report: {page}")
    if args.screenshot:
        from wamcore.eval.chromium import screenshot_page

        errors = screenshot_page(page, args.screenshot)
        for e in errors:
            logging.getLogger("wamcore.report").warning("the page logged an error: %s", e)
        print(f"screenshot: {args.screenshot}")
    return 0
