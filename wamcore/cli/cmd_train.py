"""``wamcore train stage1|stage2 --config RUN.yaml``; multi-GPU / multi-node under torchrun."""

from __future__ import annotations

from wamcore.cli.flags import add_no_progress
from wamcore.overrides import add_set_arg


def register(sub) -> None:
    p = sub.add_parser("train", help="train stage 1 (latent world model) or stage 2 (policy)",
                       description="Single process: wamcore train stage2 --config run.yaml. Several GPUs or "
                                   "nodes: torchrun --nproc_per_node N -m wamcore.cli.main train stage2 --config run.yaml")
    p.add_argument("stage", choices=["stage1", "stage2"])
    p.add_argument("--config", required=True, help="run config (YAML or JSON) with policy, data and stage sections")
    add_no_progress(p, "no progress bar")
    p.add_argument("--allow-config-change", action="store_true",
                   help="resume even though the config differs from the checkpoint's (logged in config_changes.jsonl)")
    add_set_arg(p)
    p.add_argument("--log", nargs="+", choices=["tensorboard", "wandb"], metavar="TRACKER",
                   help="also log to these trackers: tensorboard, wandb (the stage's log field; needs "
                        "pip install 'wamcore[tracking]'); metrics.jsonl is always written")
    p.set_defaults(func=run)


def check_inputs(cfg, stage: str, source: str) -> None:
    """Refuse, before any work, a run whose dataset or (stage 2) backbone adapter is not there."""
    from wamcore.data.lerobot import DatasetError, LeRobotDataset
    from wamcore.errors import ConfigError
    from wamcore.plugins import UnknownAdapterError, get_adapter_class

    try:
        cfg.stage(stage)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from exc
    try:
        LeRobotDataset(cfg.data.dataset)
    except DatasetError as exc:
        raise ConfigError(f"{source}: data.dataset: {exc}") from exc
    if stage == "stage2":
        try:
            get_adapter_class(cfg.policy.backbone.adapter)
        except UnknownAdapterError as exc:
            raise ConfigError(f"{source}: policy.backbone.adapter: {exc}") from exc


def run(args) -> int:
    from wamcore.train.config import load_run_config
    from wamcore.train.loop import train
    from wamcore.train.stages import Stage1Runner, Stage2Runner

    overrides = list(args.overrides)
    if args.log:
        overrides.append(f"{args.stage}.log=[jsonl, {', '.join(dict.fromkeys(args.log))}]")
    cfg = load_run_config(args.config, overrides)
    check_inputs(cfg, args.stage, args.config)
    runner = Stage1Runner() if args.stage == "stage1" else Stage2Runner()
    result = train(cfg, runner, progress=not args.no_progress, allow_config_change=args.allow_config_change)
    print(f"{args.stage}: finished at step {result.last_metrics.get('step', '?')}; "
          f"checkpoint {result.final_checkpoint}; metrics {result.run_dir / 'metrics.jsonl'}")
    return 0
