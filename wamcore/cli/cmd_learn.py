"""``wamcore learn``: the CPU recipe (record wide, check held out, train, evaluate, baseline)."""

from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser("learn", help="the CPU recipe: demonstrations -> trained policy -> held-out evaluation",
                       description="Every step resumes: rerun with the same --out to continue.")
    own = p.add_subparsers(dest="learn_command", metavar="ACTION")
    r = own.add_parser("run", help="run recipe steps (default: all but own, in order)")
    r.add_argument("--out", required=True, help="recipe folder (dataset, frame cache, checkpoints, eval results)")
    r.add_argument("--size", default="cpu",
                   help="cpu (the recipe), cpu_official_style (the target at its official slot), cpu_roam (issue "
                        "39's val/test protocol, the target roaming over held-out slots; draw 0 measured on val: "
                        "results/learn/roam/draw0), cpu_objects10 (issue 40: the ten libero_object tasks under "
                        "that protocol, each scene's own held-out slots; not run yet), ci "
                        "(every step, tiny) or a JSON/YAML file of RecipeSize fields")
    r.add_argument("--steps", nargs="+", help="some of: record record_clean check stage1 stage2 eval val test own "
                                              "baseline plot (default: all but own; with a protocol: record "
                                              "record_clean check stage1 stage2 val test baseline plot)")
    r.add_argument("--draw", type=int, default=None, metavar="K",
                   help="full draw K of the size: its recording's placement seed and training seed move by K")
    r.add_argument("--allow-test-reuse", action="store_true",
                   help="let the test step evaluate past the ledger's limit (test_ledger.json counts it)")
    r.add_argument("--backbone", default="qwen3vl", help="adapter of the cpu preset (default qwen3vl)")
    r.add_argument("--ablate-subgoal", action="store_true",
                   help="the subgoal ablation: the expert reads h_t alone (own stage-2 folder, same data and seed)")
    r.add_argument("--family", default=None, metavar="BACKBONE",
                   help="another backbone family's arm on this run's recording and stage 1 (own stage-2 folder "
                        "train_<family>, evaluations tagged <family>; steps stage2 val test plot)")
    r.add_argument("--frozen-world", action="store_true",
                   help="with --family: its stage 2 loads the main arm's world model (teacher and decoder D at "
                        "size.test_checkpoint, with their digest), frozen (the paper's level 3)")
    r.add_argument("--stage2-stop-at", type=int, default=None, metavar="STEP",
                   help="end stage 2 at this checkpoint step, same config and schedule (rerun without it to go on)")
    r.add_argument("--mujoco-gl", default="egl", choices=["egl", "osmesa"])
    r.add_argument("--no-progress", action="store_true")
    from wamcore.overrides import add_set_arg

    add_set_arg(r)  # keys of the run config the recipe trains with (stage2.optim.lr_expert=1e-4)
    r.set_defaults(func=run)
    c = own.add_parser("check-placements", help="prove a recording's placements are not evaluation init states")
    c.add_argument("dataset", help="a dataset recorded by wamcore record (placement metadata per episode)")
    c.add_argument("--suites", nargs="+", default=None,
                   help="evaluation suites to compare with (default: libero_object libero_object_swap)")
    c.add_argument("--tol", type=float, default=None, help="coincidence distance in metres (default 0.01)")
    c.add_argument("--mujoco-gl", default="egl", choices=["egl", "osmesa"])
    c.set_defaults(func=check)
    o = own.add_parser("open-loop", help="open-loop action error of a policy on recorded frames (ladder rung 3; "
                                         "chunk ensembling off)")
    o.add_argument("policy", help="a stage-2 checkpoint folder or a deploy export")
    o.add_argument("--dataset", required=True, help="a recording (wamcore record / learn run)")
    o.add_argument("--episodes", default="all",
                   help="'all', 'train' / 'val' (the split of --val-episodes, as training made it) or a "
                        "comma-separated list of episode indices")
    o.add_argument("--val-episodes", type=int, default=0, help="data.val_episodes of the training run")
    o.add_argument("--actions", type=int, default=8, help="actions compared per frame (the executed part of a chunk)")
    o.add_argument("--every", type=int, default=4, help="compare at every n-th frame")
    o.add_argument("--seed", type=int, default=0, help="noise seed of the policy's chunks")
    o.add_argument("--json-out", help="write the result here (atomically) as well as to stdout")
    o.add_argument("--no-progress", action="store_true")
    o.set_defaults(func=open_loop)
    h = own.add_parser("health", help="the latent's health report of a stage-1 or stage-2 checkpoint "
                                      "(held-out episodes; docs/stage1.md)")
    h.add_argument("checkpoint", help="a stage-1 or stage-2 checkpoint folder")
    h.add_argument("--dataset", default=None, help="the recording (default: the one the checkpoint was trained on)")
    h.add_argument("--val-episodes", type=int, default=None,
                   help="held-out episodes, the last ones (default: data.val_episodes of the training run)")
    h.add_argument("--weights", default="auto", choices=["auto", "raw", "ema"],
                   help="auto (default): the moving average where the run kept one, as eval, export and serve "
                        "load it; raw: the trained weights; ema: the average or an error")
    h.add_argument("--json-out", help="write the report here (atomically) as well as to stdout")
    h.set_defaults(func=health)
    s = own.add_parser("subgoal-arms", help="what the subgoal is worth to the expert: open-loop action error with "
                                            "the subgoal from the mapper's z_hat, the teacher's z*, a shuffled "
                                            "z_hat, z = 0 and the current frame (held-out episodes)")
    s.add_argument("checkpoint", help="a stage-2 checkpoint folder")
    s.add_argument("--dataset", default=None, help="the recording (default: the one the checkpoint was trained on)")
    s.add_argument("--val-episodes", type=int, default=None,
                   help="held-out episodes, the last ones (default: data.val_episodes of the training run)")
    s.add_argument("--weights", default="auto", choices=["auto", "raw", "ema"],
                   help="auto (default): the moving average where the run kept one, as deployed")
    s.add_argument("--max-pairs", type=int, default=512, help="held-out windows compared (default 512)")
    s.add_argument("--seed", type=int, default=0, help="seed of the shuffle and of the flow noise")
    s.add_argument("--json-out", help="write the result here (atomically) as well as to stdout")
    s.set_defaults(func=subgoal_arms_cmd)
    w = own.add_parser("world-digest", help="the sha256 of a checkpoint's world model (teacher + decoder D), for "
                                            "stage2.world_from.digest: train another backbone on it, frozen")
    w.add_argument("checkpoint", help="a stage-1 or stage-2 checkpoint folder")
    w.set_defaults(func=world_digest_cmd)
    x = own.add_parser("index", help="generate INDEX.md and INDEX.json of a results folder (one row per evaluation)")
    x.add_argument("root", nargs="?", default="results/learn", help="the results folder (default results/learn)")
    x.set_defaults(func=index)
    g = own.add_parser("ledger", help="the test ledger of a recipe run: how many test evaluations it has had")
    g.add_argument("out", help="the recipe run's --out folder")
    g.set_defaults(func=ledger)
    sp = own.add_parser("spec", help="the eval spec of a size's split (test, a val set, record) for wamcore eval --spec")
    sp.add_argument("--size", default="cpu_roam", help="a named size or a size file (default cpu_roam)")
    sp.add_argument("--split", required=True, help="test, the name of one of the size's val sets, or record")
    sp.add_argument("--draw", type=int, default=None, metavar="K", help="full draw K of the size (the recording's seed)")
    sp.add_argument("--out", default=None, help="write the spec here (atomically) as well as to stdout")
    sp.set_defaults(func=split_spec_cmd)
    d = own.add_parser("draws", help="full draws side by side: each one's test evaluation against its clean "
                                     "recording's nearest replay (exact p), its val sets, mean and range")
    d.add_argument("runs", nargs="+", help="the draws' recipe --out folders")
    d.add_argument("--arm", default="subgoal", choices=["subgoal", "no_subgoal"])
    d.add_argument("--out", default=None, help="write draws.json and draws.md into this folder (atomically)")
    d.set_defaults(func=draws)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def world_digest_cmd(args) -> int:
    from wamcore.train.checkpoint import open_checkpoint
    from wamcore.train.stages import world_digest

    ckpt = open_checkpoint(args.checkpoint)
    digest = world_digest(ckpt.weights())
    print(f"{digest}  {ckpt.path} ({ckpt.kind}, step {ckpt.step})")
    return 0


def run(args) -> int:
    from pydantic import ValidationError

    from wamcore.errors import UsageError, WamcoreError
    from wamcore.learn.recipe import load_size, run_recipe, with_draw

    try:
        size = load_size(args.size) if args.draw is None else with_draw(load_size(args.size), args.draw)
        result = run_recipe(args.out, size, backbone=args.backbone, steps=tuple(args.steps) if args.steps else None,
                            ablate_subgoal=args.ablate_subgoal, mujoco_gl=args.mujoco_gl,
                            progress=not args.no_progress, stage2_stop_at=args.stage2_stop_at,
                            overrides=args.overrides, allow_test_reuse=args.allow_test_reuse,
                            family=args.family, frozen_world=args.frozen_world)
    except WamcoreError:
        raise
    except (ValueError, ValidationError, OSError, RuntimeError) as exc:  # a size, step or folder it cannot use
        raise UsageError(str(exc)) from exc
    print(json.dumps(result, indent=2, default=str))
    return 0


def index(args) -> int:
    from wamcore.errors import UsageError
    from wamcore.learn.index import write_index

    try:
        print(json.dumps(write_index(args.root), indent=2))
    except (ValueError, OSError) as exc:
        raise UsageError(str(exc)) from exc
    return 0


def split_spec_cmd(args) -> int:
    from wamcore.errors import UsageError
    from wamcore.io import atomic_write_text
    from wamcore.learn.recipe import load_size, split_spec, with_draw

    try:
        size = load_size(args.size) if args.draw is None else with_draw(load_size(args.size), args.draw)
        text = split_spec(size, args.split).to_json()
    except ValueError as exc:
        raise UsageError(str(exc)) from exc
    if args.out:
        atomic_write_text(args.out, text + "\n")
    print(text)
    return 0


def draws(args) -> int:
    from pathlib import Path

    from wamcore.errors import UsageError, WamcoreError
    from wamcore.io import atomic_write_json, atomic_write_text
    from wamcore.learn.draws import draws_table, render_markdown

    try:
        table = draws_table(args.runs, args.arm)
    except WamcoreError:
        raise
    except (ValueError, OSError) as exc:
        raise UsageError(str(exc)) from exc
    md = render_markdown(table)
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        atomic_write_json(Path(args.out) / "draws.json", table)
        atomic_write_text(Path(args.out) / "draws.md", md)
    print(md)
    return 0


def ledger(args) -> int:
    from pathlib import Path

    from wamcore.errors import UsageError
    from wamcore.eval.protocol import ledger_summary

    if not Path(args.out).is_dir():
        raise UsageError(f"{args.out}: no recipe run there")
    print(json.dumps(ledger_summary(args.out), indent=2))
    return 0


def check(args) -> int:
    from wamcore.errors import UsageError, WamcoreError
    from wamcore.eval.heldout import COINCIDE_TOL, EVAL_SUITES, check_heldout

    try:
        verdict = check_heldout(args.dataset, tuple(args.suites or EVAL_SUITES),
                                COINCIDE_TOL if args.tol is None else args.tol, mujoco_gl=args.mujoco_gl)
    except WamcoreError:
        raise
    except (ValueError, OSError) as exc:  # a dataset without placement metadata, or none at all
        raise UsageError(str(exc)) from exc
    print(json.dumps(verdict, indent=2))
    return 0 if verdict["ok"] else 1  # 1: coincidences found (the verdict says which)


def _episodes(arg: str, n: int, val: int) -> list[int]:
    from wamcore.errors import UsageError

    if val < 0 or val >= n:
        raise UsageError(f"--val-episodes {val}: the dataset has {n} episodes")
    if arg == "all":
        return list(range(n))
    if arg == "train":
        return list(range(n - val))
    if arg == "val":
        if not val:
            raise UsageError("--episodes val needs --val-episodes > 0")
        return list(range(n - val, n))
    try:
        eps = [int(x) for x in arg.split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"--episodes {arg!r}: expected all, train, val or indices like 0,3,5") from None
    bad = [e for e in eps if not 0 <= e < n]
    if bad or not eps:
        raise UsageError(f"--episodes {arg!r}: indices must lie in 0..{n - 1}")
    return eps


def open_loop(args) -> int:
    from wamcore.data.lerobot import LeRobotDataset
    from wamcore.eval.open_loop import open_loop_error
    from wamcore.io import atomic_write_json
    from wamcore.export.loader import load_policy

    import sys

    ds = LeRobotDataset(args.dataset)
    episodes = _episodes(args.episodes, ds.num_episodes, args.val_episodes)
    # ensembling off: a chunk blended with the previous call's would make each frame's error
    # depend on --every and on the order of the calls
    policy = load_policy(args.policy, seed=args.seed, inference={"chunk_ensemble": 0.0})
    print("open-loop: chunk ensembling off (inference.chunk_ensemble = 0): each frame's chunk is the "
          "policy's answer to that frame alone", file=sys.stderr)
    obs = policy.observation
    result = open_loop_error(policy, ds, episodes, mean_action=policy.normalizer.stats[obs.action_key].mean,
                             actions=args.actions, every=args.every, views=obs.views,
                             state_key=obs.state_key or "observation.state", action_key=obs.action_key,
                             progress=not args.no_progress)
    result = {"policy": str(args.policy), "dataset": str(args.dataset), "selection": args.episodes, **result}
    if args.json_out:
        atomic_write_json(args.json_out, result)
    print(json.dumps(result, indent=2))
    return 0


def subgoal_arms_cmd(args) -> int:
    import sys

    from wamcore.errors import UsageError, WamcoreError
    from wamcore.eval.subgoal_arms import checkpoint_subgoal_arms, format_arms
    from wamcore.io import atomic_write_json

    if args.max_pairs < 2:
        raise UsageError(f"--max-pairs {args.max_pairs}: expected at least 2 (the shuffled arm needs a partner)")
    try:
        result = checkpoint_subgoal_arms(args.checkpoint, args.dataset, args.val_episodes, weights=args.weights,
                                         max_pairs=args.max_pairs, seed=args.seed)
    except WamcoreError:
        raise
    except (ValueError, OSError) as exc:
        raise UsageError(str(exc)) from exc
    print(format_arms(result), file=sys.stderr)
    if args.json_out:
        atomic_write_json(args.json_out, result)
    print(json.dumps(result, indent=2))
    return 0


def health(args) -> int:
    import sys

    from wamcore.errors import UsageError, WamcoreError
    from wamcore.io import atomic_write_json
    from wamcore.train.stages import checkpoint_health

    try:
        report = checkpoint_health(args.checkpoint, args.dataset, args.val_episodes, weights=args.weights)
    except WamcoreError:
        raise
    except (ValueError, OSError) as exc:
        raise UsageError(str(exc)) from exc
    print(report["line"], file=sys.stderr)
    if args.json_out:
        atomic_write_json(args.json_out, report)
    print(json.dumps(report, indent=2))
    return 0
