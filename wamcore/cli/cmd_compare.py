"""``wamcore compare A B``: paired success rates, exact McNemar p-values, retention criterion."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("compare", help="paired comparison of two results folders (B against reference A)")
    p.add_argument("results_a", help="reference results folder (or results .jsonl beside an eval_spec.json)")
    p.add_argument("results_b", help="candidate results folder")
    p.add_argument("--max-drop", type=float, default=2.0, help="retention criterion: largest allowed pooled drop, pp")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--out", help="also write the JSON result to this file")
    p.add_argument("--allow-incomplete", action="store_true",
                   help="compare only the complete pairs when episodes of the eval spec are missing (warns loudly)")
    p.add_argument("--suites", nargs="+", metavar="SUITE",
                   help="compare only these suites (each folder's eval spec cut down to them first)")
    p.set_defaults(func=run)


def run(args) -> int:
    import json
    import sys
    from pathlib import Path

    from wamcore.errors import UsageError
    from wamcore.eval.results import atomic_write_text
    from wamcore.eval.stats import compare_folders, compare_table, incomplete_warning

    try:
        result = compare_folders(args.results_a, args.results_b, max_drop_pp=args.max_drop,
                                 allow_incomplete=args.allow_incomplete, suites=args.suites)
    except (ValueError, OSError) as exc:  # a folder that is not a results folder, unreadable, or incomplete
        raise UsageError(str(exc)) from exc
    if incomplete_warning(result):
        print(incomplete_warning(result), file=sys.stderr)
    text = json.dumps(result, indent=2)
    if args.out:
        atomic_write_text(Path(args.out), text + "\n")
    print(text if args.json else compare_table(result))
    return 0
