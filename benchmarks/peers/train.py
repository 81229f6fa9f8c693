"""Train a LeRobot peer (ACT or Diffusion Policy) on a wamcore-recorded LeRobot v3 dataset.

Runs in wamcore's environment (``.venv/bin/python benchmarks/peers/train.py ...``) and trains
with LeRobot's own entry point, ``lerobot-train`` of the peer environment made by
``benchmarks/peers/setup_venv.sh`` (default ``.venv-peers``), from scratch: no pretrained
weights (ACT's ``pretrained_backbone_weights`` is set to null; Diffusion's is null already),
on the CPU, no hub, no wandb, no evaluation environment.

    .venv/bin/python benchmarks/peers/train.py --policy act --dataset runs/learn/dataset \\
        --out runs/peers/act --steps 3000 --batch-size 8 [-- --policy.dim_model=256 ...]

The dataset: LeRobot reads image features (PNG frames in the parquet,
``libero_features(size, camera_dtype="image")``) as they are. A dataset with video features,
or an ``--image-size`` other than the recorded one, is first copied by wamcore's reader and
writer into ``OUT/dataset`` as PNG image features (resized with PIL's bilinear filter when
asked; the copy's episodes, actions, states, tasks and episode metadata are the source's), so
the peer environment needs no video decoder (LeRobot's torchcodec needs FFmpeg's libraries).

What it writes into ``OUT``: ``lerobot/`` (lerobot-train's output_dir; the checkpoint the peer
server loads is ``lerobot/checkpoints/last/pretrained_model``), ``train.log`` (its output) and
``train_peer.json``: the full lerobot-train command, the policy's saved config, the dataset
(path, episodes, frames, image size, whether it was copied), steps, batch size, samples seen
(steps x batch size, as LeRobot counts them), wall time of the whole command and of the
training loop alone (first to last training step, from the time each log line arrived), the
loss curve LeRobot logged, and the peer environment's package versions.

``--time-budget-s S`` sizes the run to a wall-clock budget instead of ``--steps``: a
calibration run of ``--calibrate-steps`` steps (into ``OUT/calibrate``) measures seconds per
training step, and the run gets ``floor(S / step_s)`` steps; both numbers land in the JSON.

Per-policy settings, beyond LeRobot's defaults (each overridable by the arguments after ``--``,
which go to lerobot-train last): ACT ``chunk_size`` = ``--chunk-size`` (default 50) and
``n_action_steps`` = chunk_size. Diffusion ``horizon`` = ``--chunk-size`` (default 16),
``n_obs_steps`` = 1 (the eval harness observes only at chunk boundaries, so a two-frame
history would be two frames a chunk apart, not one step as in training), ``n_action_steps`` =
``--n-action-steps`` (default 8), ``drop_n_last_frames`` = horizon - n_action_steps -
n_obs_steps + 1 as LeRobot defines it. The served chunk is what ``predict_action_chunk``
returns (ACT: chunk_size actions; Diffusion: n_action_steps); the eval spec's
``actions_per_chunk`` picks the executed prefix.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DEFAULT_VENV = REPO / ".venv-peers"
POLICIES = ("act", "diffusion")
CAMERA_DTYPES = ("image", "video")


class PeerError(RuntimeError):
    pass


def dataset_summary(root: Path) -> dict:
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise PeerError(f"--dataset {root}: no meta/info.json there (not a LeRobot v3 dataset)")
    info = json.loads(info_path.read_text())
    if info.get("codebase_version") != "v3.0":
        raise PeerError(f"--dataset {root}: codebase_version {info.get('codebase_version')!r}, expected 'v3.0'")
    feats = info.get("features", {})
    cams = {k: ft for k, ft in feats.items() if ft.get("dtype") in CAMERA_DTYPES}
    if not cams:
        raise PeerError(f"--dataset {root}: no camera feature (dtype image or video) in meta/info.json")
    for need in ("observation.state", "action"):
        if need not in feats:
            raise PeerError(f"--dataset {root}: meta/info.json has no {need!r} feature")
    sizes = {}
    for k, ft in cams.items():
        shape, names = list(ft["shape"]), [str(n).lower() for n in (ft.get("names") or [])]
        h, w = (shape[1], shape[2]) if names and names[0].startswith("c") else (shape[0], shape[1])
        sizes[k] = [int(h), int(w)]
    return {"path": str(root), "episodes": int(info["total_episodes"]), "frames": int(info["total_frames"]),
            "fps": int(info["fps"]), "cameras": {k: ft["dtype"] for k, ft in cams.items()}, "image_hw": sizes,
            "state_dim": int(feats["observation.state"]["shape"][0]), "action_dim": int(feats["action"]["shape"][0])}


def trained_frames(root: Path, extra: list[str]) -> int:
    """Frames of the episodes lerobot-train reads: all, or those ``--dataset.episodes=[...]`` names."""
    from wamcore.data.lerobot import LeRobotDataset

    ds = LeRobotDataset(root, check_videos=False)
    picked = [a.split("=", 1)[1] for a in extra if a.startswith("--dataset.episodes=")]
    episodes = json.loads(picked[-1]) if picked else range(ds.num_episodes)
    bad = [e for e in episodes if not 0 <= int(e) < ds.num_episodes]
    if bad:
        raise PeerError(f"--dataset.episodes names {bad}, the dataset {root} has episodes 0..{ds.num_episodes - 1}")
    return int(sum(ds.episode_length(int(e)) for e in episodes))


def copy_as_images(src: Path, dst: Path, size: int | None) -> None:
    """wamcore's reader -> wamcore's writer, cameras as PNG image features (resized when ``size``)."""
    import numpy as np
    from PIL import Image

    from wamcore.data.lerobot import LeRobotDataset, LeRobotWriter

    ds = LeRobotDataset(src)
    feats = {}
    for k, ft in ds.features.items():
        if k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
            continue
        ft = {kk: vv for kk, vv in ft.items() if kk in ("dtype", "shape", "names")}
        if k in ds.camera_keys:
            h, w = summary_hw(ds, k)
            s = size or h
            ft = {"dtype": "image", "shape": [s, s if size else w, 3], "names": ["height", "width", "channels"]}
        feats[k] = ft
    tmp = dst.with_name(dst.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    writer = LeRobotWriter(tmp, fps=ds.fps, features=feats, robot_type=ds.info.get("robot_type"), resume=False)
    skip = ("index", "length", "task", "tasks", "key", "success")
    for ep in ds.episodes:
        e = ep["index"]
        frames = ds.episode_frames(e)
        out = {}
        for k in feats:
            v = frames[k]
            if k in ds.camera_keys and size:
                v = np.stack([np.asarray(Image.fromarray(f).resize((size, size), Image.BILINEAR)) for f in v])
            out[k] = v
        extra = {k: v for k, v in ep.items() if k not in skip and isinstance(v, (bool, int, float, str))}
        if isinstance(ep.get("success"), bool):
            extra["success"] = ep["success"]
        writer.add_episode(out, task=ep["task"], extra=extra, key=ep.get("key"))
    writer.finalize()
    ds.close()
    tmp.rename(dst)


def summary_hw(ds, key: str) -> tuple[int, int]:
    from wamcore.data.lerobot import camera_hw

    return camera_hw(key, ds.features[key])


def policy_args(policy: str, chunk: int | None, n_action: int | None) -> list[str]:
    if policy == "act":
        c = chunk or 50
        return [f"--policy.chunk_size={c}", f"--policy.n_action_steps={n_action or c}",
                "--policy.pretrained_backbone_weights=null"]
    h, n_obs = chunk or 16, 1
    a = n_action or 8
    if a > h - n_obs + 1:
        raise PeerError(f"--n-action-steps {a}: Diffusion needs n_action_steps <= horizon - n_obs_steps + 1 = {h - n_obs + 1}")
    return [f"--policy.horizon={h}", f"--policy.n_obs_steps={n_obs}", f"--policy.n_action_steps={a}",
            f"--policy.drop_n_last_frames={h - a - n_obs + 1}", "--policy.pretrained_backbone_weights=null"]


STEP_RE = re.compile(r"step:(\S+) smpl:(\S+) .*?loss:([0-9.eE+-]+)")
START_MARK = "Start offline training"


def big_number(s: str) -> float:
    mult = {"K": 1e3, "M": 1e6, "B": 1e9, "T": 1e12, "Q": 1e15}
    return float(s[:-1]) * mult[s[-1]] if s and s[-1] in mult else float(s)


def run_lerobot(cmd: list[str], log_path: Path, env: dict, log_freq: int | None = None,
                batch_size: int | None = None) -> dict:
    """Run lerobot-train, teeing its output into ``log_path`` with arrival times; returns timings.

    LeRobot prints step and sample counts rounded ("1K" for 1,000 to 1,499), so with
    ``log_freq`` the k-th logged line is step k * log_freq (it logs when step % log_freq == 0) and
    its samples that times ``batch_size``."""
    t0 = time.monotonic()
    t_start = t_last = None
    curve = []
    tail: list[str] = []
    with open(log_path, "w") as log:
        log.write("$ " + shlex.join(cmd) + "\n")
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                                cwd=REPO, bufsize=1)
        assert proc.stdout is not None
        for line in proc.stdout:
            now = time.monotonic() - t0
            log.write(line)
            tail = (tail + [line.rstrip()])[-40:]
            if START_MARK in line:
                t_start = now
            m = STEP_RE.search(line)
            if m:
                step = (len(curve) + 1) * log_freq if log_freq else int(big_number(m.group(1)))
                samples = step * batch_size if log_freq and batch_size else int(big_number(m.group(2)))
                curve.append({"step": step, "samples": samples, "loss": float(m.group(3)), "t_s": round(now, 3)})
            if "Checkpoint policy after step" in line:
                t_last = now
        rc = proc.wait()
    wall = time.monotonic() - t0
    if rc != 0:
        raise PeerError(f"lerobot-train exited with {rc}; its last lines (all of them in {log_path}):\n"
                        + "\n".join(tail))
    return {"wall_s": round(wall, 3), "loop_s": round(t_last - t_start, 3) if t_start and t_last else None,
            "loss_curve": curve}


def peer_versions(python: Path) -> dict:
    code = ("import importlib.metadata as m, json; print(json.dumps({n: m.version(n) for n in "
            "('lerobot', 'torch', 'torchvision')}))")
    out = subprocess.run([str(python), "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                epilog="Arguments after -- go to lerobot-train as they are, last.")
    p.add_argument("--policy", required=True, choices=POLICIES)
    p.add_argument("--dataset", required=True, type=Path, help="a LeRobot v3 dataset folder (wamcore record's)")
    p.add_argument("--out", required=True, type=Path, help="output folder (must not hold a run yet)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--steps", type=int, help="training steps")
    g.add_argument("--time-budget-s", type=float, help="wall-clock budget of the training loop, seconds")
    p.add_argument("--calibrate-steps", type=int, default=30, help="steps of the calibration run (--time-budget-s)")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--image-size", type=int, help="train at SxS (default: the recorded size; other sizes copy the dataset)")
    p.add_argument("--chunk-size", type=int, help="ACT chunk_size (default 50) / Diffusion horizon (default 16)")
    p.add_argument("--n-action-steps", type=int, help="Diffusion n_action_steps (default 8); ACT: chunk_size")
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--num-workers", type=int, default=0, help="DataLoader workers (0: in the training process)")
    p.add_argument("--threads", type=int, help="torch threads (OMP_NUM_THREADS) for lerobot-train")
    p.add_argument("--log-freq", type=int, default=50)
    p.add_argument("--save-freq", type=int, help="checkpoint every N steps (default: only at the end)")
    p.add_argument("--peer-venv", type=Path, default=DEFAULT_VENV)
    p.add_argument("--nice", type=int, default=19, help="niceness of lerobot-train (default 19)")
    args = p.parse_args(argv)
    try:
        return train(args, extra)
    except PeerError as exc:
        print(f"train.py: error: {exc}", file=sys.stderr)
        return 2


def build_cmd(args, extra: list[str], dataset: Path, out_dir: Path, steps: int) -> list[str]:
    exe = args.peer_venv / "bin" / "lerobot-train"
    cmd = ["nice", "-n", str(args.nice)] if args.nice else []
    return cmd + [
        str(exe), f"--policy.type={args.policy}", "--policy.device=cpu", "--policy.use_amp=false",
        "--policy.push_to_hub=false", f"--dataset.repo_id=wamcore/{dataset.name}", f"--dataset.root={dataset}",
        f"--output_dir={out_dir}", f"--job_name=peer-{args.policy}", f"--steps={steps}",
        f"--batch_size={args.batch_size}", f"--num_workers={args.num_workers}", f"--seed={args.seed}",
        f"--log_freq={min(args.log_freq, steps)}", f"--save_freq={args.save_freq or steps}", "--eval_freq=0",
        "--wandb.enable=false", *policy_args(args.policy, args.chunk_size, args.n_action_steps), *extra,
    ]


def train(args, extra: list[str]) -> int:
    exe = args.peer_venv / "bin" / "lerobot-train"
    if not exe.exists():
        raise PeerError(f"{exe} does not exist: make the peer environment with bash benchmarks/peers/setup_venv.sh")
    if args.out.exists() and any(args.out.iterdir()):
        raise PeerError(f"--out {args.out} is not empty; choose a new folder")
    from wamcore.data.lerobot import recording_digest

    src = args.dataset.resolve()
    summary = dataset_summary(src)
    summary["recording_digest"] = recording_digest(src)  # benchmarks/peers/table.py checks it
    hw = {tuple(v) for v in summary["image_hw"].values()}
    recorded = next(iter(hw))[0] if len(hw) == 1 and next(iter(hw))[0] == next(iter(hw))[1] else None
    needs_copy = any(d == "video" for d in summary["cameras"].values()) or (
        args.image_size is not None and args.image_size != recorded)
    args.out.mkdir(parents=True, exist_ok=True)
    out = args.out.resolve()
    dataset = src
    if needs_copy:
        dataset = out / "dataset"
        print(f"[peers] copying {src} as PNG image features"
              + (f" at {args.image_size}x{args.image_size}" if args.image_size else "") + f" into {dataset}", flush=True)
        t = time.monotonic()
        copy_as_images(src, dataset, args.image_size if args.image_size != recorded else None)
        copy_s = time.monotonic() - t
    env = dict(os.environ, PYTHONUNBUFFERED="1", TQDM_DISABLE="1", HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1",
               WANDB_MODE="disabled", HF_HOME=str(out / ".hf"))
    if args.threads:
        env.update(OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads))
    calibration = None
    steps = args.steps
    if args.time_budget_s is not None:
        c = args.calibrate_steps
        ccmd = build_cmd(args, extra, dataset, out / "calibrate", c)
        ccmd[ccmd.index(f"--log_freq={min(args.log_freq, c)}")] = "--log_freq=1"
        print(f"[peers] calibrating: {c} steps", flush=True)
        r = run_lerobot(ccmd, out / "calibrate.log", env, log_freq=1, batch_size=args.batch_size)
        curve = r["loss_curve"]
        if len(curve) < 3:
            raise PeerError(f"calibration logged {len(curve)} steps; raise --calibrate-steps")
        # seconds per step past the first (warm-up) steps, from the arrival times of the step lines
        k = len(curve) // 3
        step_s = (curve[-1]["t_s"] - curve[k]["t_s"]) / (curve[-1]["step"] - curve[k]["step"])
        steps = max(1, math.floor(args.time_budget_s / step_s))
        calibration = {"steps": c, "step_s": round(step_s, 4), "wall_s": r["wall_s"], "budget_s": args.time_budget_s,
                       "steps_for_budget": steps}
        print(f"[peers] {step_s:.3f} s/step -> {steps} steps for {args.time_budget_s:.0f} s", flush=True)
    if steps < 1:
        raise PeerError(f"--steps {steps}: expected at least 1")
    cmd = build_cmd(args, extra, dataset, out / "lerobot", steps)
    print("[peers] " + shlex.join(cmd), flush=True)
    timing = run_lerobot(cmd, out / "train.log", env, log_freq=min(args.log_freq, steps), batch_size=args.batch_size)
    ckpt = out / "lerobot" / "checkpoints" / "last" / "pretrained_model"
    if not (ckpt / "config.json").is_file():
        raise PeerError(f"lerobot-train finished but {ckpt}/config.json is missing (see {out / 'train.log'})")
    record = {
        "format": 1,
        "peer": args.policy,
        "entry_point": "lerobot-train (lerobot.scripts.lerobot_train:main)",
        "command": cmd,
        "extra_args": extra,
        "versions": peer_versions(args.peer_venv / "bin" / "python"),
        "dataset": {**summary, "trained_on": str(dataset), "copied_as_images": needs_copy,
                    "image_size": args.image_size or recorded,
                    **({"copy_s": round(copy_s, 2)} if needs_copy else {})},
        "steps": steps,
        "batch_size": args.batch_size,
        "samples_seen": steps * args.batch_size,
        # over the frames of the episodes trained on (--dataset.episodes may name fewer than recorded)
        "epochs": round(steps * args.batch_size / trained_frames(src, extra), 3),
        "trained_frames": trained_frames(src, extra),
        "wall_s": timing["wall_s"],
        "train_loop_s": timing["loop_s"],
        "calibration": calibration,
        "checkpoint": str(ckpt),
        "policy_config": json.loads((ckpt / "config.json").read_text()),
        "loss_curve": timing["loss_curve"],
        "machine": {"cpus": os.cpu_count(), "threads": args.threads, "nice": args.nice},
    }
    (out / "train_peer.json").write_text(json.dumps(record, indent=2) + "\n")
    print(f"[peers] {args.policy}: {steps} steps, {record['samples_seen']} samples in {timing['wall_s']:.0f} s "
          f"(loop {timing['loop_s']}); checkpoint {ckpt}; record {out / 'train_peer.json'}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
