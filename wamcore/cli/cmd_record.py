"""``wamcore record``: run a policy (the scripted policy) in LIBERO and write a LeRobot v3 dataset."""

from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser("record", help="record policy rollouts in the LIBERO simulator as a LeRobot v3 dataset",
                       description="Rerunning into the same --out resumes without duplicating episodes.")
    p.add_argument("--policy", required=True,
                   help="scripted | zero | module:factory | checkpoint/export folder | hub id org/name")
    p.add_argument("--revision", help="branch, tag or commit of a hub id --policy")
    p.add_argument("--preset", required=True, help="eval spec: paper | smoke | a JSON/YAML spec file")
    p.add_argument("--out", required=True, help="dataset folder")
    p.add_argument("--workers", type=int, default=1, help="parallel simulator processes")
    p.add_argument("--image-size", type=int, help="camera frames stored at SxS (the spec's policy_image_size)")
    p.add_argument("--render-size", type=int, help="simulator render size (default: the spec's, at least --image-size)")
    p.add_argument("--suites", nargs="+", help="suites to record (default: the spec's)")
    p.add_argument("--tasks", nargs="+", help="task indices or names, for every suite (default: the spec's)")
    p.add_argument("--trials", type=int, help="trials per task (init states 0..N-1)")
    p.add_argument("--max-steps", type=int, help="policy steps per episode before a failure is declared")
    p.add_argument("--after-success-steps", type=int, default=None,
                   help="most steps run after the first success (release and retreat; default 120)")
    p.add_argument("--no-stop-on-done", action="store_true",
                   help="always run the full --after-success-steps, even when the policy reports it is done")
    p.add_argument("--keep-failures", action="store_true", help="keep failed episodes too, with success=false")
    p.add_argument("--no-cameras", action="store_true",
                   help="render nothing, store states, actions and placements only (a source for blind replay)")
    p.add_argument("--placements", choices=["official", "wide"], default="official",
                   help="official: trial i starts from the task's init state i; wide: from object placements "
                        "sampled over the scene's floor area (held out from evaluation)")
    p.add_argument("--placement-seed", type=int, default=None, help="seed of the wide placements (>= 1000)")
    p.add_argument("--mujoco-gl", default="egl", choices=["egl", "osmesa"], help="offscreen rendering backend")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    from wamcore.cli.flags import add_trust_remote_code

    add_trust_remote_code(p)
    p.set_defaults(func=run)


def _task_ref(text: str):
    return int(text) if text.lstrip("-").isdigit() else text


def build_spec(args):
    """The preset (or spec file) with the command-line overrides applied."""
    from pathlib import Path

    from wamcore.errors import UsageError
    from wamcore.eval.spec import PRESETS, SuiteSpec, get_preset, load_spec, upstream_max_steps

    if args.preset in PRESETS:
        spec = get_preset(args.preset)
    elif Path(args.preset).is_file():
        spec = load_spec(args.preset)
    else:
        raise UsageError(f"--preset {args.preset!r}: expected one of {sorted(PRESETS)} or an existing spec file")
    data = spec.model_dump(mode="python")
    by_name = {s["name"]: s for s in data["suites"]}
    names = args.suites or list(by_name)
    suites = []
    for name in names:
        base = by_name.get(name, {})
        # a suite not in the spec: its upstream step budget (LIBERO-PRO variants: of the suite they vary)
        default_steps = base.get("max_steps") or upstream_max_steps(name)
        tasks = tuple(_task_ref(t) for t in args.tasks) if args.tasks else base.get("tasks", "all")
        suites.append(SuiteSpec(name=name, tasks=tasks, max_steps=args.max_steps or default_steps))
    data["suites"] = tuple(suites)
    if args.trials is not None:
        data["trials_per_task"] = args.trials
    if args.image_size is not None:
        data["policy_image_size"] = args.image_size
        data["render_size"] = max(data["render_size"], args.image_size)
    if args.render_size is not None:
        data["render_size"] = args.render_size
    if getattr(args, "placements", "official") == "wide":
        data["placements"] = {"kind": "wide", **({"seed": args.placement_seed} if args.placement_seed is not None else {})}
    elif getattr(args, "placement_seed", None) is not None:
        raise UsageError("--placement-seed: only meaningful with --placements wide")
    return type(spec).model_validate(data)


def run(args) -> int:
    from pydantic import ValidationError

    from wamcore.errors import UsageError
    from wamcore.eval.policies import resolve_policy
    from wamcore.eval.record import RecordOptions, record_dataset

    try:
        if args.workers < 1:
            raise UsageError(f"--workers: expected >= 1, got {args.workers}")
        spec = build_spec(args)
        opts = {"keep_failures": args.keep_failures, "stop_on_policy_done": not args.no_stop_on_done}
        if args.no_cameras:
            spec, opts["cameras"] = spec.model_copy(update={"render_cameras": False}), False
        if args.after_success_steps is not None:
            opts["after_success_steps"] = args.after_success_steps
        options = RecordOptions(**opts)
        policy = resolve_policy(args.policy, horizon=spec.actions_per_chunk, revision=args.revision,
                                trust_remote_code=args.trust_remote_code)
        info = {"policy": args.policy, "name": policy.metadata().get("name"),
                **({"revision": args.revision} if args.revision else {})}
    except (ValueError, ValidationError, OSError, TypeError) as exc:  # a --preset, option or --policy it cannot use
        raise UsageError(str(exc)) from exc
    try:
        result = record_dataset(policy, spec, args.out, options=options, workers=args.workers, policy_info=info,
                                progress=not args.no_progress, mujoco_gl=args.mujoco_gl)
    except (ValueError, OSError) as exc:  # an --out it cannot write
        raise UsageError(str(exc)) from exc
    pooled = result["eval"]["pooled"]
    print(json.dumps({"dataset": str(args.out), "recorded_now": result["recorded"],
                      "dropped_failures_now": result["dropped_failures"], "episodes": result["episodes"],
                      "frames": result["frames"], "wall_s": result["wall_s"],
                      "success_rate": pooled["success_rate"], "attempted": pooled["episodes"]}, indent=2))
    return 0
