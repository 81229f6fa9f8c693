"""``wamcore eval``: closed-loop LIBERO evaluation of a policy into a results folder."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("eval", help="evaluate a policy in the LIBERO simulator (paired, resumable)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--policy", help="zero | scripted | replay:DATASET[:nearest|first] | module:factory | "
                                      "checkpoint/export folder | hub id org/name")
    src.add_argument("--policy-url", help="ws://host:port of a policy server: 'wamcore serve' or any openpi-protocol server")
    spec = p.add_mutually_exclusive_group()
    spec.add_argument("--preset", default=None, help="eval spec preset: paper | smoke (default: paper)")
    spec.add_argument("--spec", help="eval spec file (JSON or YAML, fields of wamcore.eval.EvalSpec)")
    p.add_argument("--revision", help="branch, tag or commit of a hub id --policy")
    p.add_argument("--out", required=True, help="results folder (rerunning into it resumes)")
    p.add_argument("--workers", type=int, default=1, help="parallel simulator processes")
    p.add_argument("--shard", help="K/N: evaluate only shard K (0-based) of N")
    p.add_argument("--video", action="store_true", help="write one mp4 per episode under OUT/videos")
    p.add_argument("--video-fps", type=int, default=20,
                   help="video frame rate, a divisor of the 20 Hz control rate; only these frames are rendered")
    p.add_argument("--mujoco-gl", default="egl", choices=["egl", "osmesa"], help="offscreen rendering backend")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--report", action="store_true",
                   help="at the end, write the rollout report (one HTML page) to OUT/report/index.html")
    from wamcore.cli.flags import add_learned_policy_args
    from wamcore.overrides import add_set_arg
    from wamcore.serve.openpi import add_layout_args

    add_learned_policy_args(p)
    add_set_arg(p)  # fields of the eval spec (trials_per_task=5, suites.0.tasks=[0,1])
    key = p.add_mutually_exclusive_group()
    key.add_argument("--api-key-file", metavar="FILE",
                     help="--policy-url: send the API key in FILE, as openpi's client does (no key is sent unless asked)")
    key.add_argument("--api-key-from-env", action="store_true",
                     help="--policy-url: send the API key in $WAMCORE_API_KEY")

    add_layout_args(p)  # how observations map onto an openpi server's keys (--policy-url)
    p.set_defaults(func=run)


def build_spec(args):
    """The eval spec of --spec / --preset with the --set overrides merged (what the folder saves)."""
    from wamcore.eval.spec import EvalSpec, get_preset, load_spec

    spec = load_spec(args.spec) if args.spec else get_preset(args.preset or "paper")
    if not getattr(args, "overrides", None):
        return spec
    from wamcore.overrides import apply_overrides, parse_overrides, validate

    parsed = parse_overrides(args.overrides)
    return validate(EvalSpec, apply_overrides(spec.model_dump(mode="json"), parsed, EvalSpec), parsed,
                    args.spec or f"preset {args.preset or 'paper'}")


def run(args) -> int:
    from pydantic import ValidationError

    from wamcore.cli.flags import inference_from_args
    from wamcore.errors import UsageError
    from wamcore.eval.keys import parse_shard
    from wamcore.eval.policies import resolve_policy
    from wamcore.eval.results import summary_markdown
    from wamcore.eval.runner import run_eval

    try:
        spec = build_spec(args)
        shard = parse_shard(args.shard)
        if args.policy_url:
            if args.weights != "auto" or inference_from_args(args):
                raise ValueError("--weights, --sample-temperature, --chunk-ensemble and --guidance-scale apply to a "
                                 "--policy folder; "
                                 "a --policy-url server samples as it was started")
            from wamcore.serve.client import RemotePolicy, client_api_key
            from wamcore.serve.openpi import layout_from_args

            policy = RemotePolicy(args.policy_url, layout=layout_from_args(args),
                                  api_key=client_api_key(args.policy_url, args.api_key_file, args.api_key_from_env))
            policy.check_replan(spec.actions_per_chunk)
            # what answers (source, weights and their digest, inference settings): a resume against a
            # server that now serves another policy is refused, whatever its URL
            info = {"policy": "remote", "url": args.policy_url, "name": policy.metadata().get("name"),
                    "server": policy.reported()}
        else:
            inference = inference_from_args(args)
            policy = resolve_policy(args.policy, horizon=spec.actions_per_chunk, revision=args.revision,
                                    weights=args.weights, inference=inference,
                                    trust_remote_code=args.trust_remote_code)
            info = {"policy": args.policy, "name": policy.metadata().get("name"),
                    **({"revision": args.revision} if args.revision else {}),
                    **({"weights": args.weights} if args.weights != "auto" else {}),
                    **({"inference": inference} if inference else {})}
    except (ValueError, ValidationError, OSError, TypeError) as exc:  # a --spec, --shard or --policy it cannot use
        raise UsageError(str(exc)) from exc
    try:
        summary = run_eval(policy, spec, args.out, workers=args.workers, shard=shard, video=args.video,
                           video_fps=args.video_fps, policy_info=info, progress=not args.no_progress,
                           mujoco_gl=args.mujoco_gl)
    except (ValueError, OSError) as exc:  # --workers, --video-fps, or an --out it cannot write
        raise UsageError(str(exc)) from exc
    print(summary_markdown(summary))
    if args.policy:
        from pathlib import Path

        from wamcore.train.tracking import log_eval_summary

        if (Path(args.policy) / "config.json").is_file() and log_eval_summary(args.policy, summary):
            print(f"eval summary logged to the tracker run of {Path(args.policy).parent.parent}")
    if args.report:
        from pathlib import Path

        from wamcore.eval.report import build_report

        print(f"report: {build_report(args.out, Path(args.out) / 'report')}")
    return 0
