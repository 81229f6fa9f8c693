"""``wamcore demo``: from nothing to an evaluated, exported policy on one CPU machine.

1. record a small LeRobot v3 dataset in the LIBERO simulator with the scripted policy;
2. train Stage 1 (latent world model) and Stage 2 (policy) briefly with the tiny preset of
   the chosen backbone;
3. export the deploy checkpoint and verify it;
4. evaluate the exported policy closed loop;
5. write a report folder: configs, metrics, loss plot, eval table, a rollout video, and a
   PCA picture of h_t, h_{t+Delta} and the predicted subgoal.

Every stage resumes: rerunning with the same ``--out`` continues where it stopped.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import PositiveInt

from wamcore.io import atomic_write_json, atomic_write_text, library_versions
from wamcore.specs import StrictModel

logger = logging.getLogger(__name__)


class DemoSize(StrictModel):
    """How much the demo records, trains and evaluates."""

    record_tasks: tuple[int, ...]
    record_trials: PositiveInt
    image_size: PositiveInt = 64
    stage1_steps: PositiveInt
    stage1_batch: PositiveInt = 16
    stage2_steps: PositiveInt
    stage2_batch: PositiveInt = 8
    delta: PositiveInt = 8
    val_episodes: int = 1
    eval_tasks: tuple[int, ...] = (0,)
    eval_trials: PositiveInt = 1
    eval_max_steps: PositiveInt = 120
    workers: PositiveInt = 2
    #: the demo shows every part run, so it reports the latent's health (README.md of the report)
    #: instead of stopping on a collapsed one; `wamcore train` and `wamcore learn` stop
    allow_collapsed_latent: bool = True


SIZES: dict[str, DemoSize] = {
    # about ten minutes on a 2-core CPU
    "default": DemoSize(record_tasks=(0, 1, 2), record_trials=3, stage1_steps=400, stage2_steps=200,
                        val_episodes=2, eval_tasks=(0, 1), eval_max_steps=120),
    # the same path at the smallest size that still exercises every stage (CI)
    "ci": DemoSize(record_tasks=(0,), record_trials=2, stage1_steps=30, stage1_batch=8, stage2_steps=8,
                   stage2_batch=4, val_episodes=1, eval_tasks=(0,), eval_max_steps=16, workers=1),
}
SUITE = "libero_object"


def _say(step: int, total: int, text: str) -> None:
    logger.info("[%d/%d] %s", step, total, text)


def _record_spec(size: DemoSize):
    from wamcore.eval.spec import EvalSpec, SuiteSpec, UPSTREAM_MAX_STEPS

    return EvalSpec(suites=(SuiteSpec(name=SUITE, tasks=size.record_tasks, max_steps=UPSTREAM_MAX_STEPS[SUITE]),),
                    trials_per_task=size.record_trials, render_size=size.image_size * 2,
                    policy_image_size=size.image_size, hard_reset=False)


def _eval_spec(size: DemoSize):
    from wamcore.eval.spec import EvalSpec, SuiteSpec

    return EvalSpec(suites=(SuiteSpec(name=SUITE, tasks=size.eval_tasks, max_steps=size.eval_max_steps),),
                    trials_per_task=size.eval_trials, render_size=size.image_size * 2,
                    policy_image_size=size.image_size, hard_reset=False)


#: the README section the report points to (tests/demo checks that it exists)
LEARN_SECTION = ("Train a policy on a CPU: 47/50 on libero_object and 49/50 on swap, on the keys its levers were "
                 "chosen on, where the nearest demonstration replayed blind gets 37/50 and 26/50")


def backbone_family(name: str) -> dict:
    """Which backbone a run used, as ``wamcore adapters`` lists it (name, distribution, class, width)."""
    from wamcore.plugins import list_adapters

    info = next((a for a in list_adapters() if a.name == name), None)
    if info is None:
        return {"adapter": name}
    d = info.describe()
    return {"adapter": name, "distribution": info.distribution, "version": info.version,
            "backbone_class": d.get("backbone_class"), "hidden_size": d.get("hidden_size"), "views": d.get("views")}


def expectations(size: DemoSize, stage2_final: dict, pooled: dict, health1: dict | None = None,
                 health2: dict | None = None, family: dict | None = None) -> str:
    """The report's first page: what this short run shows and what it cannot, with its own numbers."""
    from wamcore.world.health import stage1_line, stage2_line

    lines = []
    if health1:
        lines.append("- " + stage1_line(health1) + ("  (collapsed: the latent carries nothing)"
                                                    if health1.get("collapsed") else ""))
    if health2:
        lines.append("- " + stage2_line(health2))
    health = ("\n## Is the latent action alive?\n\nHeld-out episodes (`stage1_health.json`, `stage2_health.json`; "
              "docs/stage1.md says how to read them):\n\n" + "\n".join(lines) + "\n") if lines else ""
    flow = stage2_final.get("flow")
    flow_text = "n/a" if flow is None else f"{flow:.3f}"
    succ, n = pooled["successes"], pooled["episodes"]
    fam = family or {}
    backbone = (f"Backbone: `{fam['adapter']}` ({fam.get('backbone_class') or 'unknown class'}, hidden size "
                f"{fam.get('hidden_size')}, from {fam.get('distribution')} {fam.get('version')}), tiny preset.\n\n"
                if fam else "")
    return f"""# What this demo shows, and what it cannot

{backbone}This run recorded {len(size.record_tasks) * size.record_trials} scripted demonstrations, trained stage 1 for
{size.stage1_steps} steps and stage 2 for {size.stage2_steps} steps at the tiny preset with random initial weights,
exported and verified the deploy checkpoint, and evaluated it closed loop on {n} episodes of at most
{size.eval_max_steps} control steps. Closed-loop success: {succ} / {n}. Final stage-2 flow loss: {flow_text}.

What it shows: every part of the pipeline runs on this machine and fits together (recording, both
training stages, the bitwise-verified export, the simulator loop, the report).

What it cannot show: a policy that works. {size.stage2_steps} stage-2 steps from random weights leave the
flow loss far above where closed-loop success begins (in `wamcore learn`'s CPU recipe the first
successes came with the loss near 0.2 after thousands of steps on 40 demonstrations), and the
episode cap of {size.eval_max_steps} steps is shorter than many expert demonstrations (100 to 180 steps on
libero_object task 0). Expect 0 successes here; a nonzero count is luck, not skill. `wamcore learn
run` trains longer on more demonstrations; what it measured is in the README section
"{LEARN_SECTION}".
{health}"""


def run_config(backbone: str, dataset: Path, out: Path, size: DemoSize, overrides: list[str] | None = None):
    """The demo's run config; ``overrides`` are ``--set KEY=VALUE`` items of the run config."""
    from wamcore.policy.presets import tiny_policy_config
    from wamcore.train.config import with_overrides

    policy = tiny_policy_config(backbone, name=f"demo-{backbone}")
    return with_overrides({
        "policy": policy.model_dump(mode="json"),
        "data": {"dataset": str(dataset), "delta": size.delta, "val_episodes": size.val_episodes},
        "stage1": {"steps": size.stage1_steps, "batch_size": size.stage1_batch, "output_dir": str(out / "stage1"),
                   "log_every": 5, "checkpoint_every": max(size.stage1_steps // 2, 1), "optim": {"lr_world": 1e-3},
                   "device": "auto", "health": {"allow_collapsed_latent": size.allow_collapsed_latent}},
        "stage2": {"steps": size.stage2_steps, "batch_size": size.stage2_batch, "output_dir": str(out / "stage2"),
                   "log_every": 5, "checkpoint_every": max(size.stage2_steps // 2, 1),
                   "optim": {"lr_backbone": 3e-4, "lr_expert": 3e-4, "lr_world": 3e-4, "lr_mapper": 3e-4},
                   "init_from": str(out / "stage1" / "checkpoints" / f"step-{size.stage1_steps:08d}"),
                   "device": "auto"},
    }, overrides)


def feature_picture(policy, dataset: Path, delta: int, out: Path) -> dict:
    """PCA colouring of h_t, the true h_{t+Delta} and the policy's subgoal on a recorded frame."""
    from wamcore.adapter import CanonicalBatch
    from wamcore.data.lerobot import LIBERO_MAIN, LIBERO_WRIST, LeRobotDataset
    from wamcore.demo.report import plot_feature_pca

    ds = LeRobotDataset(dataset)
    ep = ds.num_episodes - 1  # a held-out episode
    n = ds.episode_length(ep)
    t = min(n // 3, n - 1 - delta)
    frames = ds.video_frames(LIBERO_MAIN, ep, [t, t + delta])
    wrist = ds.video_frames(LIBERO_WRIST, ep, [t])
    lo, _ = ds.episode_range(ep)
    state = ds.column("observation.state")[lo + t][None].astype(np.float32)
    obs = CanonicalBatch([ds.episode_task(ep)], {"main": torch.from_numpy(frames[:1].copy()),
                                                 "wrist": torch.from_numpy(wrist.copy())})
    norm_state = torch.from_numpy(np.asarray(policy.normalizer.normalize("observation.state", state), np.float32))
    tr = policy.trace(obs, norm_state, noise=torch.zeros(1, policy.config.action.horizon, policy.config.action.action_dim))
    with torch.no_grad():
        h_future = policy.encoder(torch.from_numpy(frames[1:].copy()))
    h_t, h_hat = tr.h_t[0].numpy(), tr.h_hat[0].numpy()
    plot_feature_pca(frames[0], frames[1], h_t, h_future[0].numpy(), h_hat, out,
                     title=f"episode {ep}, t={t}, Δ={delta} frames: {ds.episode_task(ep)}")
    return {"episode": ep, "t": t, "mse_subgoal": float(np.mean((h_hat - h_future[0].numpy()) ** 2)),
            "mse_copy_current": float(np.mean((h_t - h_future[0].numpy()) ** 2))}


def _copy_health(run_dir: Path, kind: str, report: Path) -> dict:
    """The stage's last health report (written by train at its checkpoints) into the report."""
    src = run_dir / f"{kind}_health.json"
    if not src.is_file():
        return {}
    shutil.copyfile(src, report / src.name)
    return json.loads(src.read_text())


def run_demo(backbone: str = "qwen35", out: str | Path = "runs/demo",
             size: Literal["default", "ci"] = "default", workers: int | None = None,
             overrides: list[str] | None = None) -> dict[str, Path]:
    from wamcore.data.lerobot import LeRobotDataset
    from wamcore.demo.report import plot_losses
    from wamcore.eval.record import record_dataset
    from wamcore.eval.runner import run_eval
    from wamcore.scripted import make_scripted_policy
    from wamcore.export.export import export_checkpoint
    from wamcore.export.verify import verify_export
    from wamcore.plugins import get_adapter_class
    from wamcore.export.loader import load_policy
    from wamcore.train.loop import train
    from wamcore.train.stages import Stage1Runner, Stage2Runner

    get_adapter_class(backbone)  # an unknown backbone fails before any work
    cfg = SIZES[size]
    if workers is not None:
        cfg = cfg.model_copy(update={"workers": workers})
    out = Path(out)
    run = run_config(backbone, out / "dataset", out, cfg, overrides)  # so does a bad --set
    report = out / "report"
    (out / "config").mkdir(parents=True, exist_ok=True)
    report.mkdir(parents=True, exist_ok=True)
    total = 6
    t_start = time.perf_counter()
    timings: dict[str, float] = {}

    def lap(name: str, since: float) -> float:
        timings[name] = round(time.perf_counter() - since, 1)
        return time.perf_counter()

    # 1. demonstrations
    t = time.perf_counter()
    dataset = out / "dataset"
    rec_spec = _record_spec(cfg)
    _say(1, total, f"recording scripted demonstrations in the LIBERO simulator -> {dataset}")
    record_dataset(make_scripted_policy(), rec_spec, dataset, workers=cfg.workers)
    ds = LeRobotDataset(dataset)
    if ds.num_episodes <= cfg.val_episodes:
        raise RuntimeError(f"{dataset}: only {ds.num_episodes} successful episodes were recorded; the demo needs more "
                           f"than data.val_episodes={cfg.val_episodes}")
    t = lap("record", t)

    # 2. stage 1
    atomic_write_text(out / "config" / "run.json", json.dumps(run.model_dump(mode="json"), indent=2))
    atomic_write_json(out / "config" / "record_spec.json", rec_spec.model_dump(mode="json"))
    atomic_write_json(out / "config" / "eval_spec.json", _eval_spec(cfg).model_dump(mode="json"))
    atomic_write_json(out / "config" / "demo_size.json", {"size": size, **cfg.model_dump(mode="json")})
    _say(2, total, f"training stage 1 (latent world model) for {run.stage1.steps} steps -> {out / 'stage1'}")
    runner1 = Stage1Runner()
    s1 = train(run, runner1, progress=True)
    health1 = _copy_health(out / "stage1", "stage1", report)
    t = lap("stage1", t)

    # 3. stage 2
    _say(3, total, f"training stage 2 (policy, backbone {backbone}) for {run.stage2.steps} steps -> {out / 'stage2'}")
    s2 = train(run, Stage2Runner(), progress=True)
    health2 = _copy_health(out / "stage2", "stage2", report)
    t = lap("stage2", t)

    # 4. export and verify
    deploy = out / "export"
    _say(4, total, f"exporting the deploy checkpoint -> {deploy}")
    export_checkpoint(s2.final_checkpoint, deploy, overwrite=True)
    verdict = verify_export(s2.final_checkpoint, deploy)
    atomic_write_text(report / "verify.txt", verdict.text() + "\n")
    atomic_write_json(report / "verify.json", verdict.to_json())
    if not verdict.ok:
        raise RuntimeError(f"verify failed:\n{verdict.text()}")
    t = lap("export_verify", t)

    # 5. closed-loop evaluation of the export
    results = out / "eval"
    _say(5, total, f"evaluating the exported policy closed loop in LIBERO -> {results}")
    policy = load_policy(deploy)
    summary = run_eval(policy, _eval_spec(cfg), results, workers=min(cfg.workers, len(cfg.eval_tasks)), video=True,
                       policy_info={"name": f"demo-{backbone}", "export": str(deploy)})
    t = lap("eval", t)

    # 6. report
    _say(6, total, f"writing the report -> {report}")
    losses = plot_losses({"stage 1": out / "stage1" / "metrics.jsonl", "stage 2": out / "stage2" / "metrics.jsonl"},
                         report / "losses.png")
    pca = feature_picture(policy.policy, dataset, cfg.delta, report / "features_pca.png")
    videos = sorted((results / "videos").glob("*.mp4"))
    video = report / "rollout.mp4"
    if videos:
        shutil.copyfile(videos[0], video)
    shutil.copyfile(results / "summary.md", report / "eval_summary.md")
    for stage in ("stage1", "stage2"):
        shutil.copyfile(out / stage / "metrics.jsonl", report / f"{stage}_metrics.jsonl")
    shutil.copyfile(out / "config" / "run.json", report / "config.json")
    timings["total"] = round(time.perf_counter() - t_start, 1)
    family = backbone_family(backbone)
    facts = {"backbone": backbone, "backbone_family": family, "size": size, "episodes_recorded": ds.num_episodes, "timings_s": timings,
             "stage1_final": s1.last_metrics, "stage2_final": s2.last_metrics, "stage1_health": health1, "stage2_health": health2,
             "subgoal_picture": pca, "eval": summary.get("pooled", summary), "verify_ok": verdict.ok,
             "versions": library_versions()}
    atomic_write_json(report / "demo.json", facts)
    atomic_write_text(report / "README.md", expectations(cfg, s2.last_metrics, summary.get("pooled", summary),
                                                         health1, health2, family))
    artefacts = {
        "what to expect": report / "README.md",
        "config": report / "config.json",
        "metrics": report / "stage2_metrics.jsonl",
        "loss plot": losses,
        "eval summary": report / "eval_summary.md",
        "rollout video": video,
        "feature picture": report / "features_pca.png",
        "verify": report / "verify.txt",
        "stage-1 health": report / "stage1_health.json",
        "stage-2 health": report / "stage2_health.json",
        "deploy export": deploy,
        "dataset": dataset,
        "facts": report / "demo.json",
    }
    logger.info("demo finished in %.0f s (backbone %s, size %s)", timings["total"], backbone, size)
    return artefacts
