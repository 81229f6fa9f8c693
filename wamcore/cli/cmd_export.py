"""``wamcore export CHECKPOINT OUT`` and ``wamcore verify CHECKPOINT EXPORT``."""

from __future__ import annotations

from wamcore.cli.flags import Deprecated, add_trust_remote_code


def register(sub) -> None:
    p = sub.add_parser("export", help="write the inference-reachable part of a stage-2 checkpoint")
    p.add_argument("checkpoint", help="stage-2 checkpoint folder")
    p.add_argument("out", help="export folder to write (atomically)")
    p.add_argument("--device", default="cpu", help="device the reachability trace runs on")
    p.add_argument("--overwrite", action="store_true", help="replace an existing export folder")
    p.add_argument("--seed", type=int, default=0, help="seed of the probe inputs")
    p.add_argument("--weights", choices=["auto", "raw", "ema"], default="auto",
                   help="the checkpoint's raw weights or their moving average (train.ema); auto: the "
                        "average where the checkpoint has one (default)")
    add_trust_remote_code(p)
    p.set_defaults(func=run_export)

    v = sub.add_parser("verify", help="check an export against its training checkpoint, key by key")
    v.add_argument("checkpoint")
    v.add_argument("export")
    v.add_argument("--device", default="cpu")
    v.add_argument("--seed", type=int, default=0)
    v.add_argument("--json", action="store_true", help="print the result as JSON")
    add_trust_remote_code(v)
    v.add_argument("--json-out", help="also write the result as JSON to this file")
    # ``--out`` is a folder in the other commands; here it was this file
    v.add_argument("--out", dest="json_out", action=Deprecated, new_flag="--json-out",
                   help="deprecated spelling of --json-out")
    v.set_defaults(func=run_verify)


def run_export(args) -> int:
    from wamcore.errors import UsageError
    from wamcore.export.export import export_checkpoint

    try:
        result = export_checkpoint(args.checkpoint, args.out, device=args.device, overwrite=args.overwrite,
                                   seed=args.seed, weights=args.weights, trust_remote_code=args.trust_remote_code)
    except FileExistsError as exc:
        raise UsageError(f"{exc}; --overwrite replaces it") from exc
    s = result.summary()
    k = s["keys"]
    print(f"wrote {s['path']} from the {result.weights} weights: {k['retained']} retained, {k['training_only']} training-only, {k['alias']} alias keys; "
          f"unique parameters {s['raw_unique_params']:,} raw -> {s['deploy_unique_params']:,} deploy "
          f"({s['change_pct']:+.2f}%)")
    return 0


def run_verify(args) -> int:
    import json

    from wamcore.export.verify import verify_export
    from wamcore.io import atomic_write_json

    report = verify_export(args.checkpoint, args.export, device=args.device, seed=args.seed,
                           trust_remote_code=args.trust_remote_code)
    if args.json_out:
        atomic_write_json(args.json_out, report.to_json())
    print(json.dumps(report.to_json(), indent=2) if args.json else report.text())
    return 0 if report.ok else 1
