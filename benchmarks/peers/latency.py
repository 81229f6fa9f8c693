"""Inference latency per chunk of any openpi-protocol policy server, on real dataset frames.

The same probe for every row of the peers table: ``wamcore serve`` (openpi protocol, the
default) and ``benchmarks/peers/serve_lerobot.py`` alike. It sends ``--n`` observations, each a
frame of a LeRobot dataset (both cameras, the state, the task) under openpi's LIBERO keys, one
at a time after ``--warmup`` unrecorded ones, and reports the server's own time per request
(``server_timing.infer_ms``) and the client's round trip, median / p90 / mean, in ms.

    .venv/bin/python benchmarks/peers/latency.py --url ws://127.0.0.1:8000 \\
        --dataset runs/learn/dataset --n 50 --out results/learn/peers/latency_act.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np


def stats(xs: list[float]) -> dict:
    a = np.asarray(xs, dtype=np.float64)
    return {"p50": round(float(np.median(a)), 3), "p90": round(float(np.percentile(a, 90)), 3),
            "mean": round(float(a.mean()), 3), "n": int(a.size)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--url", required=True, help="ws://host:port")
    p.add_argument("--dataset", required=True, type=Path, help="LeRobot v3 dataset whose frames are sent")
    p.add_argument("--n", type=int, default=50)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, help="also write the JSON here")
    args = p.parse_args(argv)

    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    from wamcore.data.lerobot import LIBERO_MAIN, LIBERO_WRIST, LeRobotDataset

    ds = LeRobotDataset(args.dataset)
    host, _, port = args.url.removeprefix("ws://").rpartition(":")
    client = WebsocketClientPolicy(host=host, port=int(port))
    meta = client.get_server_metadata()
    idx = np.random.default_rng(args.seed).integers(0, ds.num_frames, args.warmup + args.n)
    infer, rtt, shape = [], [], None
    for i, k in enumerate(idx):
        f = ds.frame(int(k))
        obs = {"observation/image": f[LIBERO_MAIN], "observation/state": f["observation.state"], "prompt": f["task"]}
        if LIBERO_WRIST in ds.camera_keys:
            obs["observation/wrist_image"] = f[LIBERO_WRIST]
        t0 = time.perf_counter()
        reply = client.infer(obs)
        dt = (time.perf_counter() - t0) * 1000.0
        shape = list(np.asarray(reply["actions"]).shape)
        if i >= args.warmup:
            rtt.append(dt)
            infer.append(float(reply.get("server_timing", {}).get("infer_ms", float("nan"))))
    out = {"url": args.url, "server": {k: meta.get(k) for k in ("name", "policy_type", "horizon", "checkpoint")
                                       if k in meta},
           "dataset": str(args.dataset), "chunk_shape": shape, "infer_ms": stats(infer), "round_trip_ms": stats(rtt),
           "cpus": os.cpu_count()}
    text = json.dumps(out, indent=2)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
