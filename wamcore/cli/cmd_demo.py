"""``wamcore demo``: record, train, export, verify, evaluate and report, on a CPU machine."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("demo", help="the main job: from nothing to an evaluated, exported policy (~10 min on CPU)")
    p.add_argument("--backbone", default="qwen35", help="adapter name (default qwen35); the only thing that changes")
    p.add_argument("--out", default="runs/demo", help="output folder (rerun to resume)")
    p.add_argument("--size", choices=["default", "ci"], default="default",
                   help="'ci' runs every stage at the smallest size (CI uses it)")
    p.add_argument("--workers", type=int, default=None, help="simulator worker processes")
    from wamcore.overrides import add_set_arg

    add_set_arg(p)  # keys of the demo's run config (stage2.steps=50, policy.expert.layers=2)
    p.set_defaults(func=run)


def run(args) -> int:
    from wamcore.demo.run import run_demo
    from wamcore.errors import UsageError
    from wamcore.plugins import UnknownAdapterError, get_adapter_class

    try:
        get_adapter_class(args.backbone)
    except UnknownAdapterError as exc:
        raise UsageError(f"--backbone: {exc}") from exc
    artefacts = run_demo(backbone=args.backbone, out=args.out, size=args.size, workers=args.workers,
                         overrides=args.overrides)
    print("demo artefacts:")
    for name, path in artefacts.items():
        print(f"  {name:16s} {path}")
    return 0
