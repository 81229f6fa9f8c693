"""Choose a LeRobot peer's settings on validation keys from a small declared grid (issue 42).

A peer's users would not train it once at LeRobot's defaults: they would try a few settings and
keep the one that does best on held-out starts. This script does that, on validation keys only
(never the test split), with the same budget for every cell. Runs in wamcore's environment:

    .venv/bin/wamcore learn spec --size cpu_roam --split val_train --out val_train.json
    .venv/bin/python benchmarks/peers/grid.py --policy act --dataset runs/learn/dataset \\
        --val-spec val_train.json --out runs/peers/grid_act --time-budget-s 1318 --batch-size 8 \\
        [--grid GRID.json] [--dry-run] [-- "--dataset.episodes=[0,1,...,37]" ...]

For each cell of the grid (the cartesian product of its axes, in declared order), in turn:
``benchmarks/peers/train.py`` trains it into ``OUT/cells/<id>/`` (the cell's settings become
lerobot-train arguments after ``--``, after the arguments given after this script's ``--``,
which every cell shares); ``serve_lerobot.py`` serves it from the peer environment on a free
port (from ``--port-base``) once ``GET /healthz`` answers OK; ``wamcore eval --policy-url ...
--episode-keys`` evaluates it on each ``--val-spec`` into ``OUT/cells/<id>/eval/<spec stem>/``;
the server is stopped. A cell whose training fails is recorded as failed with the trainer's last
lines (LeRobot's own message) and the sweep goes on. Logs of every command: ``OUT/logs/``.

The grid is a JSON file ``{"axes": {name: [values, ...]}}``; the axis names of each policy and
the lerobot-train arguments they become are in ``AXIS_ARGS`` (default grids: ``DEFAULT_GRIDS``):

    act:        lr [1e-4, 3e-5] (optimizer_lr and optimizer_lr_backbone: LeRobot's 1e-5 is meant
                for a pretrained backbone, these train ResNet-18 from scratch),
                chunk [[50, 50], [20, 8]] ([chunk_size, n_action_steps]), kl_weight [10, 1]
    diffusion:  n_obs_steps [1, 2], horizon [16, 32], num_inference_steps [10, 100] (DDIM),
                also n_action_steps and lr; drop_n_last_frames is derived per cell as
                horizon - n_action_steps - n_obs_steps + 1, as train.py does
    both:       augment [true, false] (--dataset.image_transforms.enable)

Each cell has a stable id (12 hex digits of the sha256 of its sorted settings) and a readable
name (``lr=0.0001,chunk=50/50,kl_weight=10,augment=on``).

What it writes into ``OUT``: ``grid.json`` before anything runs (policy, dataset, training
budget, the val specs' sha256, the grid and the cell list; a rerun into the same OUT resumes
and is refused when any of it differs, naming the field), ``grid.jsonl`` (one line per
finished cell: ``ok`` with each split's successes / episodes / success rate, the pooled ones,
train_s, eval_s, steps, samples and epochs from the cell's ``train_peer.json``; or ``failed``
with the stage and message; each line is added by rewriting the file atomically), and at the end
``chosen.json`` (the ok cell with the highest pooled val success rate, ties to the earlier cell
in declared order) and ``grid.md``, the table it prints. A rerun skips finished cells (failed
ones too, unless ``--retry-failed``); a cell killed after training keeps its checkpoint and is
only evaluated again. Exit status 1 when no cell succeeded, 2 for a usage error.
"""

from __future__ import annotations

import argparse
import collections
import hashlib
import http.client
import itertools
import json
import math
import os
import shlex
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
DEFAULT_VENV = REPO / ".venv-peers"
POLICIES = ("act", "diffusion")

# Axis name -> lerobot-train arguments (LeRobot 0.4.4 field names, as its saved train_config.json
# spells them). "{}" takes the value; a list value fills "{0}", "{1}", ...; booleans are true/false.
AXIS_ARGS: dict[str, dict[str, list[str]]] = {
    "act": {
        # from scratch the backbone needs the same rate as the rest, not LeRobot's 1e-5
        "lr": ["--policy.optimizer_lr={}", "--policy.optimizer_lr_backbone={}"],
        "chunk": ["--policy.chunk_size={0}", "--policy.n_action_steps={1}"],
        "kl_weight": ["--policy.kl_weight={}"],
        "augment": ["--dataset.image_transforms.enable={}"],
    },
    "diffusion": {
        "n_obs_steps": ["--policy.n_obs_steps={}"],
        "horizon": ["--policy.horizon={}"],
        "n_action_steps": ["--policy.n_action_steps={}"],
        "num_inference_steps": ["--policy.noise_scheduler_type=DDIM", "--policy.num_inference_steps={}"],
        "lr": ["--policy.optimizer_lr={}"],
        "augment": ["--dataset.image_transforms.enable={}"],
    },
}
# what each axis's values must be (checked, and coerced so that 10 and 10.0 get one id)
AXIS_KINDS = {"lr": "float>0", "kl_weight": "float>=0", "chunk": "pair", "n_obs_steps": "int>0",
              "horizon": "int>0", "n_action_steps": "int>0", "num_inference_steps": "int>0", "augment": "bool"}
DEFAULT_GRIDS: dict[str, dict[str, Any]] = {
    "act": {"axes": {"lr": [1e-4, 3e-5], "chunk": [[50, 50], [20, 8]], "kl_weight": [10.0, 1.0],
                     "augment": [True, False]}},
    "diffusion": {"axes": {"n_obs_steps": [1, 2], "horizon": [16, 32], "num_inference_steps": [10, 100],
                           "augment": [True, False]}},
}
# train.py's Diffusion defaults, from which drop_n_last_frames is derived when the grid moves one
DIFFUSION_DEFAULTS = {"horizon": 16, "n_obs_steps": 1, "n_action_steps": 8}
CRITERION = "highest pooled val success rate over the --val-spec splits; ties: the earlier cell in declared order"


class GridError(RuntimeError):
    """A usage error: a grid, val spec, OUT folder or argument this script cannot use."""


class CellError(RuntimeError):
    """One cell's serve or eval step failed; the sweep records it and goes on."""

    def __init__(self, stage: str, message: str):
        super().__init__(message)
        self.stage = stage


# --------------------------------------------------------------------------- the grid


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    return repr(v) if isinstance(v, float) else str(v)


def _coerce(axis: str, i: int, v: Any, src: str) -> Any:
    kind = AXIS_KINDS[axis]
    bad = GridError(f"{src}: axes.{axis}[{i}] is {v!r}; expected "
                    + {"float>0": "a number > 0", "float>=0": "a number >= 0", "int>0": "an integer >= 1",
                       "bool": "true or false", "pair": "[chunk_size, n_action_steps], integers with "
                       "1 <= n_action_steps <= chunk_size"}[kind])
    is_num = isinstance(v, (int, float)) and not isinstance(v, bool)
    if kind.startswith("float"):
        if not is_num or not math.isfinite(v) or v < 0 or (kind == "float>0" and v == 0):
            raise bad
        return float(v)
    if kind == "int>0":
        if not is_num or not math.isfinite(v) or v != int(v) or v < 1:
            raise bad
        return int(v)
    if kind == "bool":
        if not isinstance(v, bool):
            raise bad
        return v
    if (not isinstance(v, list) or len(v) != 2 or any(isinstance(x, bool) or not isinstance(x, int) for x in v)
            or not 1 <= v[1] <= v[0]):
        raise bad
    return [int(v[0]), int(v[1])]


def load_grid(policy: str, path: Path | None) -> dict:
    """The grid of ``--grid`` (or the policy's default), checked and with its values coerced."""
    src = f"--grid {path}" if path else f"DEFAULT_GRIDS[{policy!r}]"
    if path is None:
        raw = DEFAULT_GRIDS[policy]
    else:
        try:
            raw = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            raise GridError(f"--grid {path}: cannot read it as JSON: {exc}") from exc
    if not isinstance(raw, dict) or not isinstance(raw.get("axes"), dict) or not raw["axes"]:
        raise GridError(f'{src}: expected an object {{"axes": {{name: [values, ...]}}}} with at least one axis')
    extra = sorted(set(raw) - {"axes", "note"})
    if extra:
        raise GridError(f"{src}: unknown field(s) {extra}; expected only 'axes' (and an optional 'note')")
    axes = {}
    for name, values in raw["axes"].items():
        if name not in AXIS_ARGS[policy]:
            raise GridError(f"{src}: axes.{name} is not an axis of {policy}; its axes are {sorted(AXIS_ARGS[policy])} "
                            "(AXIS_ARGS in benchmarks/peers/grid.py)")
        if not isinstance(values, list) or not values:
            raise GridError(f"{src}: axes.{name} is {values!r}; expected a non-empty list of values")
        axes[name] = [_coerce(name, i, v, src) for i, v in enumerate(values)]
        if len({json.dumps(v) for v in axes[name]}) != len(axes[name]):
            raise GridError(f"{src}: axes.{name} lists a value twice: {values!r}")
    return {"axes": axes, **({"note": raw["note"]} if "note" in raw else {})}


def cell_id(settings: dict) -> str:
    """Stable across runs and across the order the axes are declared in: sha256 of the sorted settings."""
    return hashlib.sha256(json.dumps(settings, sort_keys=True, separators=(",", ":")).encode()).hexdigest()[:12]


def cell_name(settings: dict) -> str:
    def show(v):
        if isinstance(v, bool):
            return "on" if v else "off"
        if isinstance(v, list):
            return "/".join(show(x) for x in v)
        return f"{v:g}" if isinstance(v, float) else str(v)

    return ",".join(f"{k}={show(v)}" for k, v in settings.items())


def axis_args(policy: str, axis: str, value: Any) -> list[str]:
    vals = [_fmt(x) for x in value] if isinstance(value, list) else [_fmt(value)]
    return [t.format(*vals) for t in AXIS_ARGS[policy][axis]]


def _arg_key(arg: str) -> str:
    return arg.split("=", 1)[0]


def derived_args(policy: str, settings: dict, extra: list[str], name: str) -> list[str]:
    """Diffusion's drop_n_last_frames follows horizon, n_obs_steps and n_action_steps (train.py
    sets it from its own defaults, which a grid's n_obs_steps = 2 would make wrong)."""
    if policy != "diffusion":
        return []
    given = {k: int(a.split("=", 1)[1]) for a in extra for k in DIFFUSION_DEFAULTS if _arg_key(a) == f"--policy.{k}"}
    if not any(k in settings or k in given for k in DIFFUSION_DEFAULTS):
        return []
    v = {**DIFFUSION_DEFAULTS, **given, **{k: settings[k] for k in DIFFUSION_DEFAULTS if k in settings}}
    h, o, a = v["horizon"], v["n_obs_steps"], v["n_action_steps"]
    if a > h - o + 1:
        raise GridError(f"cell {name}: Diffusion needs n_action_steps <= horizon - n_obs_steps + 1, "
                        f"here {a} > {h} - {o} + 1")
    return [f"--policy.drop_n_last_frames={h - a - o + 1}"]


DESIGNS = ("full", "one_at_a_time")


def combos(grid: dict, design: str = "full") -> list[tuple]:
    """``full``: the cartesian product of the axes in declared order (the last axis varies
    fastest); ``one_at_a_time``: the base cell (every axis at its first value), then each other
    value of each axis with the rest at the base (1 + sum(len - 1) cells: 5 for four axes of two)."""
    axes = [grid["axes"][n] for n in grid["axes"]]
    if design == "full":
        return list(itertools.product(*axes))
    if design != "one_at_a_time":
        raise GridError(f"--design {design!r}: expected one of {list(DESIGNS)}")
    base = tuple(v[0] for v in axes)
    return [base] + [base[:j] + (x,) + base[j + 1:] for j, values in enumerate(axes) for x in values[1:]]


def expand(policy: str, grid: dict, extra: list[str] | None = None, design: str = "full") -> list[dict]:
    """The cells of ``grid`` under ``design`` (:func:`combos`), in order."""
    extra = list(extra or [])
    names = list(grid["axes"])
    cells = []
    for i, combo in enumerate(combos(grid, design)):
        settings = dict(zip(names, combo))
        name = cell_name(settings)
        args = [a for n in names for a in axis_args(policy, n, settings[n])]
        args += derived_args(policy, settings, extra, name)
        cells.append({"index": i, "id": cell_id(settings), "name": name, "settings": settings, "lerobot_args": args})
    per_cell = {_arg_key(a) for c in cells for a in c["lerobot_args"]}
    for a in extra:
        if _arg_key(a) in per_cell:
            raise GridError(f"argument after --: {a!r} sets {_arg_key(a)}, which the grid sets per cell; "
                            "drop it there or drop the axis from the grid")
    return cells


# --------------------------------------------------------------------------- inputs and OUT


def load_val_spec(path: Path) -> dict:
    """A --val-spec, refused unless its split is a validation one (the grid never sees test keys)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
        if str(path).endswith((".yaml", ".yml")):
            import yaml

            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except (OSError, ValueError) as exc:
        raise GridError(f"--val-spec {path}: cannot read the eval spec: {exc}") from exc
    if not isinstance(data, dict):
        raise GridError(f"--val-spec {path}: expected an eval spec object, got {type(data).__name__}")
    split = data.get("split")
    if not isinstance(split, str) or not split.startswith("val"):
        raise GridError(f"--val-spec {path}: field 'split' is {split!r}; expected a validation split (a name "
                        "starting with 'val', as wamcore learn spec --split val_... writes): the grid is chosen "
                        "on validation keys only, never on test keys")
    return {"path": str(Path(path).resolve()), "stem": Path(path).stem, "split": split,
            "sha256": hashlib.sha256(text.encode("utf-8")).hexdigest()}


class Setup:
    """One sweep's inputs. A plain class, not a dataclass: the tests load this file by path, outside
    sys.modules, where dataclasses cannot resolve the postponed annotations."""

    def __init__(self, policy: str, dataset: Path, out: Path, val_specs: list[dict], grid: dict, cells: list[dict],
                 steps: int | None = None, time_budget_s: float | None = None, batch_size: int = 8,
                 threads: int | None = None, extra: list[str] | None = None, peer_venv: Path = DEFAULT_VENV,
                 port_base: int = 8100, workers: int = 2, serve_timeout_s: float = 600.0, mujoco_gl: str = "egl",
                 retry_failed: bool = False):
        self.policy, self.dataset, self.out, self.val_specs = policy, Path(dataset), Path(out), val_specs
        self.grid, self.cells, self.steps, self.time_budget_s = grid, cells, steps, time_budget_s
        self.batch_size, self.threads, self.extra = batch_size, threads, list(extra or [])
        self.peer_venv = Path(peer_venv)
        self.port_base, self.workers, self.serve_timeout_s = port_base, workers, serve_timeout_s
        self.mujoco_gl, self.retry_failed = mujoco_gl, retry_failed

    def doc(self) -> dict:
        """What OUT/grid.json holds: everything that makes two cells' numbers comparable."""
        return json.loads(json.dumps({
            "format": 1, "policy": self.policy, "dataset": str(self.dataset),
            "train": {"steps": self.steps, "time_budget_s": self.time_budget_s, "batch_size": self.batch_size,
                      "threads": self.threads, "extra_args": self.extra},
            "val_specs": self.val_specs, "grid": self.grid, "cells": self.cells,
        }))


def make_setup(policy: str, dataset: Path, out: Path, val_specs: list[Path], grid_path: Path | None = None,
               extra: list[str] | None = None, design: str = "full", **kw) -> Setup:
    if policy not in POLICIES:
        raise GridError(f"--policy {policy!r}: expected one of {list(POLICIES)}")
    dataset = Path(dataset).resolve()
    if not (dataset / "meta" / "info.json").is_file():
        raise GridError(f"--dataset {dataset}: no meta/info.json there (not a LeRobot v3 dataset)")
    if not val_specs:
        raise GridError("--val-spec: give at least one validation eval spec")
    specs = [load_val_spec(Path(p)) for p in val_specs]
    for key in ("stem", "split"):  # eval folders are named by stem, results keyed by split
        seen = [s[key] for s in specs]
        dup = sorted({x for x in seen if seen.count(x) > 1})
        if dup:
            raise GridError(f"--val-spec: two specs share the {key} {dup[0]!r}; give each split once")
    extra = list(extra or [])
    grid = {**load_grid(policy, grid_path), "design": design}  # in grid.json: a resume with another is refused
    if (kw.get("steps") is None) == (kw.get("time_budget_s") is None):
        raise GridError("give one of --steps N or --time-budget-s S (every cell gets the same budget)")
    for key, ok, want in (("steps", lambda v: v >= 1, "at least 1"), ("time_budget_s", lambda v: v > 0, "> 0"),
                          ("batch_size", lambda v: v >= 1, "at least 1"), ("workers", lambda v: v >= 1, "at least 1")):
        if kw.get(key) is not None and not ok(kw[key]):
            raise GridError(f"--{key.replace('_', '-')} {kw[key]}: expected {want}")
    return Setup(policy=policy, dataset=dataset, out=Path(out), val_specs=specs, grid=grid,
                 cells=expand(policy, grid, extra, design), extra=extra, **kw)


def first_difference(old: Any, new: Any, where: str = "") -> tuple[str, Any, Any] | None:
    """The first field (dotted path) where two JSON documents differ, with both values."""
    if isinstance(old, dict) and isinstance(new, dict):
        for k in list(new) + [k for k in old if k not in new]:
            at = f"{where}.{k}" if where else k
            if k not in old or k not in new:
                return at, old.get(k, "<absent>"), new.get(k, "<absent>")
            d = first_difference(old[k], new[k], at)
            if d:
                return d
        return None
    if isinstance(old, list) and isinstance(new, list) and len(old) == len(new):
        for i, (a, b) in enumerate(zip(old, new)):
            d = first_difference(a, b, f"{where}[{i}]")
            if d:
                return d
        return None
    return None if old == new else (where, old, new)


def atomic_write(path: Path, text: str) -> None:
    """Write a temp file beside ``path``, fsync, os.replace: a kill leaves the old file or the new one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def append_line(path: Path, record: dict) -> None:
    """Add one JSON line to ``path`` by rewriting the whole file atomically (never half a line)."""
    old = path.read_text(encoding="utf-8") if path.exists() else ""
    if old and not old.endswith("\n"):
        old += "\n"
    atomic_write(path, old + json.dumps(record, default=str) + "\n")


def read_records(path: Path) -> dict[str, dict]:
    """cell id -> its latest line in grid.jsonl."""
    out: dict[str, dict] = {}
    if not path.exists():
        return out
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except ValueError as exc:
            raise GridError(f"{path} line {n} is not JSON ({exc}); this script never writes such a line") from exc
        out[rec["id"]] = rec
    return out


def _short(v: Any, n: int = 200) -> str:
    r = repr(v)
    return r if len(r) <= n else r[:n] + "..."


def write_or_check_grid_doc(setup: Setup) -> None:
    """grid.json is written before anything runs; a rerun must be the same sweep to resume it."""
    path = setup.out / "grid.json"
    new = setup.doc()
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except ValueError as exc:
            raise GridError(f"--out {setup.out}: grid.json is not JSON ({exc})") from exc
        d = first_difference(old, new)
        if d:
            raise GridError(f"--out {setup.out} holds another sweep: grid.json field '{d[0]}' is {_short(d[1])} "
                            f"there, {_short(d[2])} now; rerun with the same arguments to resume, or choose a new "
                            "--out")
        return
    if setup.out.exists() and (setup.out / "grid.jsonl").exists():
        raise GridError(f"--out {setup.out}: grid.jsonl without grid.json; choose a new --out")
    atomic_write(path, json.dumps(new, indent=2) + "\n")


# --------------------------------------------------------------------------- the commands


def train_command(setup: Setup, cell: dict, cell_dir: Path) -> list[str]:
    budget = ["--steps", str(setup.steps)] if setup.steps is not None else ["--time-budget-s", str(setup.time_budget_s)]
    return [sys.executable, str(HERE / "train.py"), "--policy", setup.policy, "--dataset", str(setup.dataset),
            "--out", str(cell_dir), *budget, "--batch-size", str(setup.batch_size), "--peer-venv", str(setup.peer_venv),
            *(["--threads", str(setup.threads)] if setup.threads else []),
            "--", *setup.extra, *cell["lerobot_args"]]  # the cell's own settings last: they are what is compared


def serve_command(setup: Setup, cell_dir: Path, port: int) -> list[str]:
    return [str(setup.peer_venv / "bin" / "python"), str(HERE / "serve_lerobot.py"), str(cell_dir),
            "--host", "127.0.0.1", "--port", str(port), *(["--threads", str(setup.threads)] if setup.threads else [])]


def eval_command(setup: Setup, url: str, spec: dict, out: Path) -> list[str]:
    # --episode-keys: the server seeds each request's noise from its episode and step (reruns agree)
    return [sys.executable, "-m", "wamcore.cli.main", "eval", "--policy-url", url, "--spec", spec["path"],
            "--out", str(out), "--episode-keys", "--workers", str(setup.workers), "--no-progress",
            "--mujoco-gl", setup.mujoco_gl]


def run_logged(cmd: list[str], log_path: Path, prefix: str = "") -> tuple[int, list[str]]:
    """Run ``cmd`` (stdout and stderr together) into ``log_path``, echoing it; returns (exit code, last lines)."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    tail: collections.deque[str] = collections.deque(maxlen=400)
    with open(log_path, "w", encoding="utf-8") as log:
        log.write("$ " + shlex.join(cmd) + "\n")
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO, bufsize=1)
        try:
            assert proc.stdout is not None
            for line in proc.stdout:
                log.write(line)
                log.flush()
                tail.append(line.rstrip("\n"))
                print(prefix + line, end="", flush=True)
            rc = proc.wait()
        finally:
            if proc.poll() is None:  # interrupted: leave no trainer or evaluator behind
                proc.kill()
                proc.wait()
    return rc, list(tail)


def failure_message(lines: list[str], limit: int = 60) -> str:
    """train.py's own error (which quotes lerobot-train's last lines) or else the last lines."""
    starts = [i for i, line in enumerate(lines) if line.startswith("train.py: error:")]
    picked = lines[starts[-1]:][:limit] if starts else lines[-40:]
    return "\n".join(picked).strip() or "(no output)"


def free_port(base: int, tries: int = 200) -> int:
    for port in range(base, base + tries):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise CellError("serve", f"no free port in {base}..{base + tries - 1} (--port-base {base})")


def _log_tail(path: Path, n: int = 30) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return "(no log)"


def wait_healthy(proc: subprocess.Popen, port: int, timeout_s: float, log_path: Path) -> None:
    url = f"http://127.0.0.1:{port}/healthz"
    deadline = time.monotonic() + timeout_s
    while True:
        if proc.poll() is not None:
            raise CellError("serve", f"serve_lerobot.py exited with {proc.returncode} before {url} answered; "
                                     f"its last lines ({log_path}):\n{_log_tail(log_path)}")
        try:
            with urllib.request.urlopen(url, timeout=5) as r:
                if r.status == 200 and r.read().strip() == b"OK":
                    return
        except (OSError, http.client.HTTPException):
            pass  # not listening yet: LeRobot and torch take a while to import
        if time.monotonic() > deadline:
            raise CellError("serve", f"{url} did not answer OK within --serve-timeout-s {timeout_s:g} s "
                                     f"(the server is still starting?); its log: {log_path}")
        time.sleep(1.0)


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def serve_and_eval(setup: Setup, cell: dict, cell_dir: Path) -> dict[str, dict]:
    """Serve the cell's checkpoint, evaluate it on every val spec, stop the server; split -> rates."""
    logs = setup.out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    port = free_port(setup.port_base)
    log_path = logs / f"{cell['id']}.serve.log"
    with open(log_path, "w") as log:
        cmd = serve_command(setup, cell_dir, port)
        log.write("$ " + shlex.join(cmd) + "\n")
        log.flush()
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
    try:
        wait_healthy(proc, port, setup.serve_timeout_s, log_path)
        val = {}
        for spec in setup.val_specs:
            out = cell_dir / "eval" / spec["stem"]
            elog = logs / f"{cell['id']}.eval.{spec['stem']}.log"
            rc, lines = run_logged(eval_command(setup, f"ws://127.0.0.1:{port}", spec, out), elog,
                                   prefix=f"[grid {cell['id']} eval {spec['split']}] ")
            if rc != 0:
                raise CellError("eval", f"wamcore eval on {spec['path']} exited with {rc}; its last lines "
                                        f"({elog}):\n" + "\n".join(lines[-30:]))
            try:
                summary = json.loads((out / "summary.json").read_text())
            except (OSError, ValueError) as exc:
                raise CellError("eval", f"wamcore eval wrote no readable {out / 'summary.json'}: {exc}") from exc
            p = summary["pooled"]
            val[spec["split"]] = {"successes": p["successes"], "episodes": p["episodes"], "errors": p.get("errors", 0),
                                  "success_rate": p["success_rate"], "complete": summary.get("complete")}
        return val
    finally:
        stop(proc)  # always: a leftover server would hold the port and a core


# --------------------------------------------------------------------------- the sweep


def pool(val: dict[str, dict]) -> dict:
    s = sum(v["successes"] for v in val.values())
    n = sum(v["episodes"] for v in val.values())
    e = sum(v.get("errors", 0) for v in val.values())
    return {"successes": s, "episodes": n, "errors": e, "success_rate": s / n if n else None}


TrainCmd = Callable[[Setup, dict, Path], list[str]]
Evaluate = Callable[[Setup, dict, Path], dict]


def sweep(setup: Setup, train_cmd: TrainCmd = train_command, evaluate: Evaluate = serve_and_eval) -> list[dict]:
    """Train, serve and evaluate every cell not finished yet; returns each cell's record, in declared order.

    ``train_cmd`` and ``evaluate`` are the steps (tests swap them for ones without LeRobot)."""
    write_or_check_grid_doc(setup)
    jsonl = setup.out / "grid.jsonl"
    done = read_records(jsonl)
    n = len(setup.cells)
    for cell in setup.cells:
        tag = f"[grid {cell['index'] + 1}/{n} {cell['id']}]"
        prev = done.get(cell["id"])
        if prev and (prev["status"] == "ok" or not setup.retry_failed):
            print(f"{tag} {cell['name']}: already {prev['status']}, skipped", flush=True)
            continue
        base = {"index": cell["index"], "cell": cell["name"], "id": cell["id"], "settings": cell["settings"],
                "lerobot_args": cell["lerobot_args"]}
        cell_dir = setup.out / "cells" / cell["id"]
        record_path = cell_dir / "train_peer.json"
        peer = _peer_record(record_path)
        if peer is not None:  # trained before a kill or a failed eval: evaluate that checkpoint again
            print(f"{tag} {cell['name']}: trained already, evaluating", flush=True)
            train_s, reused = None, True
        else:
            if cell_dir.exists():  # a partial run; train.py refuses a non-empty --out
                shutil.rmtree(cell_dir)
            cell_dir.parent.mkdir(parents=True, exist_ok=True)
            print(f"{tag} {cell['name']}: training", flush=True)
            t0 = time.monotonic()
            rc, lines = run_logged(train_cmd(setup, cell, cell_dir), setup.out / "logs" / f"{cell['id']}.train.log",
                                   prefix=f"{tag} ")
            train_s, reused = round(time.monotonic() - t0, 3), False
            peer = _peer_record(record_path)
            if rc != 0 or peer is None:
                msg = (failure_message(lines) if rc != 0
                       else f"train.py exited with 0 but wrote no readable {record_path}")
                rec = {**base, "status": "failed", "stage": "train", "returncode": rc, "message": msg,
                       "train_s": train_s}
                append_line(jsonl, rec)
                done[cell["id"]] = rec
                print(f"{tag} training failed (exit {rc}); going on with the next cell", flush=True)
                continue
        if reused:
            train_s = peer.get("wall_s")
        trained = {"train_s": train_s, "train_reused": reused, "steps": peer.get("steps"),
                   "samples_seen": peer.get("samples_seen"), "epochs": peer.get("epochs"),
                   "checkpoint": peer.get("checkpoint")}
        t1 = time.monotonic()
        try:
            val = evaluate(setup, cell, cell_dir)
        except CellError as exc:
            rec = {**base, "status": "failed", "stage": exc.stage, "message": str(exc), **trained,
                   "eval_s": round(time.monotonic() - t1, 3)}
            append_line(jsonl, rec)
            done[cell["id"]] = rec
            print(f"{tag} {exc.stage} failed: {exc}", flush=True)
            continue
        rec = {**base, "status": "ok", "val": val, "pooled": pool(val), **trained,
               "eval_s": round(time.monotonic() - t1, 3)}
        append_line(jsonl, rec)
        done[cell["id"]] = rec
        print(f"{tag} pooled val success {_rate(rec['pooled'])}", flush=True)
    return [done[c["id"]] for c in setup.cells if c["id"] in done]


def _peer_record(path: Path) -> dict | None:
    """train.py's record of a finished training, or None (absent, or cut short by a kill)."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def choose(cells: list[dict], records: dict[str, dict]) -> dict | None:
    """The ok cell with the highest pooled val success rate; ties go to the earlier cell in declared order."""
    best, best_rate = None, -1.0
    for c in sorted(cells, key=lambda c: c["index"]):
        r = records.get(c["id"])
        if r is None or r["status"] != "ok":
            continue
        rate = r["pooled"]["success_rate"]
        rate = -0.5 if rate is None else rate  # no episodes: below any real rate, above nothing
        if rate > best_rate:  # strictly: an equal rate later in the order does not displace
            best, best_rate = r, rate
    return best


def _rate(v: dict | None) -> str:
    if not v or v.get("success_rate") is None:
        return "-"
    return f"{v['successes']}/{v['episodes']} ({100 * v['success_rate']:.1f} %)"


def table(setup: Setup, records: dict[str, dict], chosen: dict | None) -> str:
    splits = [s["split"] for s in setup.val_specs]
    head = ["cell", "id", "settings", "status", *(f"val {s}" for s in splits), "pooled"]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in setup.cells:
        r = records.get(c["id"])
        status = "not run" if r is None else r["status"] + (f" ({r['stage']})" if r["status"] == "failed" else "")
        if chosen is not None and chosen["id"] == c["id"]:
            status += " **chosen**"
        val = (r or {}).get("val", {})
        rows.append("| " + " | ".join([str(c["index"]), c["id"], c["name"], status,
                                       *(_rate(val.get(s)) for s in splits), _rate((r or {}).get("pooled"))]) + " |")
    return "\n".join(rows) + "\n"


def finish(setup: Setup) -> int:
    """chosen.json and the table (printed and in grid.md); 1 when no cell succeeded."""
    records = read_records(setup.out / "grid.jsonl")
    chosen = choose(setup.cells, records)
    statuses = [records[c["id"]]["status"] if c["id"] in records else "not run" for c in setup.cells]
    counts = {s: statuses.count(s) for s in ("ok", "failed", "not run")}
    doc: dict[str, Any] = {"format": 1, "policy": setup.policy, "criterion": CRITERION,
                           "val_splits": [s["split"] for s in setup.val_specs], "cells": len(setup.cells), **counts}
    if chosen is None:
        doc.update(chosen=None, reason=f"no cell succeeded ({counts['failed']} failed, {counts['not run']} not run); "
                                       f"see {setup.out / 'grid.jsonl'}")
    else:
        doc["chosen"] = {k: chosen.get(k) for k in ("index", "cell", "id", "settings", "lerobot_args", "val", "pooled",
                                                    "steps", "samples_seen", "epochs", "train_s", "checkpoint")}
    atomic_write(setup.out / "chosen.json", json.dumps(doc, indent=2) + "\n")
    md = table(setup, records, chosen)
    atomic_write(setup.out / "grid.md", md)
    print(md)
    if chosen is None:
        print(f"[grid] {doc['reason']}", file=sys.stderr)
        return 1
    print(f"[grid] chosen: cell {chosen['index']} {chosen['id']} {chosen['cell']}, pooled val success "
          f"{_rate(chosen['pooled'])}; {setup.out / 'chosen.json'}")
    return 0


def dry_run(setup: Setup) -> int:
    print(f"[grid] {setup.policy}: {len(setup.cells)} cells, axes {list(setup.grid['axes'])}; nothing is run")
    for c in setup.cells:
        cell_dir = setup.out / "cells" / c["id"]
        print(f"\n# cell {c['index']} {c['id']} {c['name']}")
        print("train: " + shlex.join(train_command(setup, c, cell_dir)))
        print("serve: " + shlex.join(serve_command(setup, cell_dir, setup.port_base)))
        for s in setup.val_specs:
            print("eval:  " + shlex.join(eval_command(setup, f"ws://127.0.0.1:{setup.port_base}", s,
                                                      cell_dir / "eval" / s["stem"])))
    return 0


def main(argv: list[str] | None = None, train_cmd: TrainCmd = train_command,
         evaluate: Evaluate = serve_and_eval) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                epilog="Arguments after -- go to every cell's lerobot-train, before the cell's own.")
    p.add_argument("--policy", required=True, choices=POLICIES)
    p.add_argument("--dataset", required=True, type=Path, help="a LeRobot v3 dataset folder (wamcore record's)")
    p.add_argument("--val-spec", required=True, action="append", type=Path,
                   help="a validation eval spec (wamcore learn spec --split val_...); repeatable")
    p.add_argument("--out", required=True, type=Path, help="sweep folder (rerunning into it resumes)")
    p.add_argument("--grid", type=Path, help='grid JSON {"axes": {name: [values]}} (default: DEFAULT_GRIDS[policy])')
    p.add_argument("--design", default="full", choices=DESIGNS,
                   help="full: every combination of the axes; one_at_a_time: the base cell (first values) and "
                        "each other value of one axis at a time (what a CPU budget allows)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--time-budget-s", type=float, help="each cell's training budget, seconds (train.py's)")
    g.add_argument("--steps", type=int, help="each cell's training steps")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--threads", type=int, help="torch threads of the trainer and the server")
    p.add_argument("--peer-venv", type=Path, default=DEFAULT_VENV)
    p.add_argument("--port-base", type=int, default=8100, help="the server gets the first free port from here")
    p.add_argument("--workers", type=int, default=2, help="wamcore eval's simulator processes")
    p.add_argument("--serve-timeout-s", type=float, default=600.0, help="how long to wait for GET /healthz")
    p.add_argument("--mujoco-gl", default="egl", choices=["egl", "osmesa"])
    p.add_argument("--retry-failed", action="store_true", help="run the cells recorded as failed again")
    p.add_argument("--dry-run", action="store_true", help="print the cells and the commands; run nothing")
    args = p.parse_args(argv)
    try:
        setup = make_setup(args.policy, args.dataset, args.out, args.val_spec, args.grid, extra, design=args.design,
                           steps=args.steps,
                           time_budget_s=args.time_budget_s, batch_size=args.batch_size, threads=args.threads,
                           peer_venv=args.peer_venv, port_base=args.port_base, workers=args.workers,
                           serve_timeout_s=args.serve_timeout_s, mujoco_gl=args.mujoco_gl,
                           retry_failed=args.retry_failed)
        if args.dry_run:
            return dry_run(setup)
        needs = (["lerobot-train"] if train_cmd is train_command else []) + (
            ["python"] if evaluate is serve_and_eval else [])
        for exe in needs:  # refuse now, not once per cell
            if not (setup.peer_venv / "bin" / exe).exists():
                raise GridError(f"--peer-venv {setup.peer_venv}: no bin/{exe} there; make the peer environment "
                                "with bash benchmarks/peers/setup_venv.sh")
        sweep(setup, train_cmd, evaluate)
        return finish(setup)
    except GridError as exc:
        print(f"grid.py: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
