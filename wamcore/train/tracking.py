"""Experiment tracking: TensorBoard and Weights & Biases, besides ``metrics.jsonl``.

``metrics.jsonl`` stays the source of truth; a tracker gets a copy of the same rows at the same
steps. A stage's ``log`` names the trackers (``[jsonl, tensorboard, wandb]``) and ``tracker``
the project, run name, tags and W&B mode. Both are the optional extra ``wamcore[tracking]``,
imported only when a run asks for them.

What goes to the tracker besides the metrics: the run config (as validated, overrides
merged), the observation contract, the health reports (the stage's own ``<kind>_health.json``
in the run folder, and for stage 2 the ``stage1_health.json`` of the stage-1 run it starts
from) and the evaluation summaries of the run's checkpoints (:func:`log_eval_summary`; W&B takes
them after the run's last step, plotted against ``eval/checkpoint_step``: it drops a row logged
below a run's last step, with a warning that ``silent=True`` hides).

A resumed run continues the same tracker run: ``tracking.json`` in the run folder keeps the
W&B run id (reopened with ``resume="allow"``), and TensorBoard purges the events after the
checkpoint the run resumes from, as ``metrics.jsonl`` drops those lines.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from wamcore.errors import ConfigError
from wamcore.io import atomic_write_json

logger = logging.getLogger(__name__)

STATE_FILE = "tracking.json"
HEALTH_FILE = "stage1_health.json"  # a stage's own report is <kind>_health.json (wamcore.train.loop)
#: train-spec fields that change no computation: a resume may change them
RESUME_FREE_FIELDS = {"train.log"} | {f"train.tracker.{k}" for k in ("project", "run_name", "tags", "mode", "dir")}


def _require(module: str, target: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise ConfigError(f"log: {target} needs the tracking extra: pip install 'wamcore[tracking]' "
                          f"({module} is not installed)") from exc


def _flat_numbers(d: Any, prefix: str) -> dict[str, float]:
    out: dict[str, float] = {}
    if isinstance(d, dict):
        for k, v in d.items():
            out.update(_flat_numbers(v, f"{prefix}/{k}"))
    elif isinstance(d, (int, float)) and not isinstance(d, bool):
        out[prefix] = float(d)
    return out


def eval_numbers(summary: dict, prefix: str = "eval") -> dict[str, float]:
    """Scalars of an eval summary: success rate and counts per suite and pooled."""
    out = {}
    for row in summary.get("suites", []):
        for k in ("success_rate", "successes", "episodes", "errors"):
            if row.get(k) is not None:
                out[f"{prefix}/{row['suite']}/{k}"] = float(row[k])
    for k in ("success_rate", "successes", "episodes", "errors"):
        v = summary.get("pooled", {}).get(k)
        if v is not None:
            out[f"{prefix}/pooled/{k}"] = float(v)
    return out


def _text(obj: Any) -> str:
    return "```json\n" + json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n```"


class _TensorBoard:
    def __init__(self, folder: Path, start_step: int):
        _require("tensorboard", "tensorboard")
        from torch.utils.tensorboard import SummaryWriter

        # the steps after the checkpoint a run resumes from are redone: drop their first attempt
        # (reports are written at start_step + 1 too, never earlier: an older step would purge)
        self.writer = SummaryWriter(str(folder), purge_step=start_step + 1 if start_step else None)

    def log(self, values: dict[str, float], step: int) -> None:
        for k, v in values.items():
            self.writer.add_scalar(k, v, step)
        self.writer.flush()

    def document(self, name: str, obj: Any, step: int) -> None:
        self.writer.add_text(name, _text(obj), step)
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


class _WandB:
    def __init__(self, spec, folder: Path, run_id: str | None, name: str, config: dict, last_step: int = 0,
                 state_path: Path | None = None):
        wandb = _require("wandb", "wandb")
        #: the highest step this run has logged (kept in tracking.json): W&B drops a row logged
        #: below it, online and offline, with a warning that silent=True hides
        self.last_step, self.state_path = int(last_step), state_path
        folder.mkdir(parents=True, exist_ok=True)
        t = spec.tracker
        self.run = wandb.init(project=t.project, name=name, tags=list(t.tags), mode=t.mode, dir=str(folder),
                              id=run_id, resume="allow" if run_id else None, config=config,
                              settings=wandb.Settings(console="off", x_disable_stats=True, silent=True))

    @property
    def id(self) -> str:
        return self.run.id

    def log(self, values: dict[str, float], step: int) -> None:
        self.run.log(values, step=step)
        self.last_step = max(self.last_step, int(step))

    def log_eval(self, values: dict[str, float], step: int, name: str) -> None:
        """An eval of the checkpoint of ``step``, plotted against ``<name>/checkpoint_step``: the run
        has logged training steps up to its end already, so the row goes after the last one."""
        x = f"{name}/checkpoint_step"
        self.run.define_metric(x)
        self.run.define_metric(f"{name}/*", step_metric=x)
        at = max(int(step), self.last_step + 1)
        self.run.log({**values, x: float(step)}, step=at)
        self.last_step = at

    def document(self, name: str, obj: Any, step: int) -> None:
        self.run.summary[name] = obj

    def close(self) -> None:
        self.run.finish()
        if self.state_path is not None and self.state_path.is_file():
            state = json.loads(self.state_path.read_text())
            atomic_write_json(self.state_path, {**state, "wandb_step": self.last_step})


class Tracker:
    """The trackers of one training run (none when the spec logs only JSONL)."""

    def __init__(self, backends: list, run_dir: Path | None = None, kind: str = "stage1"):
        self.backends, self.run_dir, self.kind = backends, run_dir, kind

    def log(self, row: dict, step: int | None = None) -> None:
        if not self.backends:
            return
        step = int(row["step"] if step is None else step)
        values = {k: float(v) for k, v in row.items() if k != "step" and isinstance(v, (int, float))
                  and not isinstance(v, bool)}
        for b in self.backends:
            b.log(values, step)

    def log_eval(self, values: dict[str, float], step: int, name: str = "eval") -> None:
        """Eval numbers of the checkpoint of ``step`` (a backend that cannot log below its last step
        puts them after it, against their own ``<name>/checkpoint_step`` axis)."""
        for b in self.backends:
            if hasattr(b, "log_eval"):
                b.log_eval(values, step, name)
            else:
                b.log(values, step)

    def document(self, name: str, obj: Any, step: int = 0) -> None:
        """A report (config, contract, health, eval summary) as text, with its numbers as scalars."""
        for b in self.backends:
            b.document(name, obj, step)
            numbers = _flat_numbers(obj, name) if name.endswith("_health") else {}
            if numbers:
                b.log(numbers, step)

    def close(self, step: int = 0) -> None:
        if not self.backends:
            return
        health = self.run_dir / f"{self.kind}_health.json" if self.run_dir is not None else None
        if health is not None and health.is_file():  # the stage's health report, of its last checkpoint
            self.document(f"{self.kind}_health", json.loads(health.read_text()), step)
        for b in self.backends:
            b.close()
        self.backends = []


def _folder(spec, run_dir: Path) -> Path:
    return Path(spec.tracker.dir) if spec.tracker.dir else run_dir


def _open(spec, run_dir: Path, kind: str, start_step: int, config: dict, purge: bool = True) -> list:
    state_path = run_dir / STATE_FILE
    state = json.loads(state_path.read_text()) if state_path.is_file() else {}
    name = spec.tracker.run_name or state.get("name") or f"{kind}-{run_dir.resolve().name}"
    backends: list = []
    folder = _folder(spec, run_dir)
    if "tensorboard" in spec.log:
        backends.append(_TensorBoard(folder / "tensorboard" / ("" if purge else "eval"), start_step if purge else 0))
    if "wandb" in spec.log:
        wb = _WandB(spec, folder, state.get("wandb_run_id"), name, config,
                    last_step=state.get("wandb_step", 0), state_path=state_path)
        backends.append(wb)
        state["wandb_run_id"] = wb.id
    atomic_write_json(state_path, {**state, "name": name, "log": list(spec.log), "dir": str(folder),
                                   "tracker": spec.tracker.model_dump(mode="json")})
    return backends


def open_tracker(spec, run_dir: Path, kind: str, start_step: int, run_config: dict, observation: dict | None,
                 is_main: bool = True) -> Tracker:
    """The tracker of a training run at ``start_step`` (0: a new run): the run config and the
    observation contract are logged on opening, and for stage 2 the stage-1 run's health
    report. Imports nothing when the spec logs only JSONL."""
    if not is_main or set(spec.log) <= {"jsonl"}:
        return Tracker([])
    run_dir = Path(run_dir)
    tracker = Tracker(_open(spec, run_dir, kind, start_step, {"run": run_config, "observation": observation}),
                      run_dir, kind)
    at = start_step + 1  # the first step this call logs
    tracker.document("run_config", run_config, at)
    if observation is not None:
        tracker.document("observation", observation, at)
    init_from = (run_config.get(kind) or {}).get("init_from")
    if init_from:
        health = Path(init_from).parent.parent / HEALTH_FILE  # stage1/checkpoints/step-N -> stage1/
        if health.is_file():
            tracker.document("stage1_health", json.loads(health.read_text()), at)
    return tracker


def log_eval_summary(checkpoint: str | Path, summary: dict, name: str = "eval") -> bool:
    """Log an eval summary of a training checkpoint to its run's tracker run (the one
    ``tracking.json`` names), at the checkpoint's step. False when the run has no tracker."""
    from wamcore.train.config import TrainSpec

    checkpoint = Path(checkpoint)
    run_dir = checkpoint.parent.parent
    state_path = run_dir / STATE_FILE
    if not state_path.is_file():
        return False
    state = json.loads(state_path.read_text())
    try:
        step = int(checkpoint.name.split("-")[1])
    except (IndexError, ValueError):
        step = 0
    spec = TrainSpec.model_validate({"output_dir": str(run_dir), "log": state["log"], "tracker": state["tracker"]})
    tracker = Tracker(_open(spec, run_dir, "eval", step, {}, purge=False))
    tracker.log_eval(eval_numbers(summary, name), step, name)
    tracker.document(f"{name}_summary", {"checkpoint_step": step, **summary}, step)  # the latest evaluated
    tracker.close(step)
    return True


def log_eval_summaries(points: list[tuple[str | Path, dict]], name: str = "eval") -> bool:
    """:func:`log_eval_summary` of each (checkpoint, summary), in the order of the checkpoints'
    steps whatever order they were evaluated in (a curve's points then read left to right)."""
    def step(point) -> int:
        try:
            return int(Path(point[0]).name.split("-")[1])
        except (IndexError, ValueError):
            return 0

    logged = False
    for checkpoint, summary in sorted(points, key=step):
        logged = log_eval_summary(checkpoint, summary, name) or logged
    return logged


__all__ = ["HEALTH_FILE", "RESUME_FREE_FIELDS", "STATE_FILE", "Tracker", "eval_numbers", "log_eval_summaries",
           "log_eval_summary", "open_tracker"]
