"""``wamcore serve`` under load: 1, 4 and 16 concurrent openpi clients, then a soak.

Starts ``wamcore serve`` (openpi protocol, API key on, loopback) in its own process. By default
it serves a tiny policy whose answer is an exact function of the observation
(``wamcore.serve.echo``), so the numbers are the server's (decode, policy call, encode,
websocket) and every answer is checked against the observation its client sent. With
``--policy EXPORT`` (a deploy export or checkpoint folder) it serves that policy as a user
would (``--replan-steps``, chunk ensembling as saved): what a robot fleet gets; the first
``--check`` answers of every client are compared with the in-process policy replaying the same
connection (episode ``openpi/0``, steps ``--replan-steps`` apart). Each client is openpi's own
``WebsocketClientPolicy`` in a thread of this process, sending ``--requests`` observations in
openpi's LIBERO layout (two ``--image-size`` px views, 8-D state, a prompt). Then
``--soak`` requests (spread over 4 clients) with the server's resident memory read from
/proc before and after.

    nice -n 19 python benchmarks/serve_load.py --out results/bench/serve-load

Reports requests/s, p50 / p99 latency per request, errors (exceptions and wrong answers) and
the server's RSS; writes OUT.json and OUT.md. Loopback only; every loop is bounded.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:")) / 1024


def _observation(rng, size: int, prompt: str) -> dict:
    return {"observation/image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            "observation/wrist_image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            "observation/state": rng.standard_normal(8).astype(np.float32), "prompt": prompt}


class Reference:
    """The answers a client must get: the echo function, or the in-process policy replaying the
    client's connection (its first ``check`` requests; later ones are checked for shape only)."""

    def __init__(self, policy_ref: str, replan_steps: int, check: int):
        self.learned = ":" not in policy_ref
        self.replan_steps, self.check = replan_steps, check
        if self.learned:
            from wamcore.export.loader import load_policy

            self.policy = load_policy(policy_ref)

    def pool(self, rng, size: int, c: int) -> list[dict]:
        return [_observation(rng, size, f"client {c} task {i}") for i in range(8)]  # distinct per client

    def answers(self, pool: list[dict], requests: int) -> list[np.ndarray | None]:
        from wamcore.serve.echo import echo_actions

        if not self.learned:
            want = [echo_actions(o["observation/state"], o["observation/image"], o["prompt"]) for o in pool]
            return [want[r % len(pool)] for r in range(requests)]
        from wamcore.protocol import ObservationBatch
        from wamcore.serve.openpi import OpenpiLayout, resize_to

        hw = self.policy.observation.image_hw
        own, out = self.policy.session(), []
        for r in range(min(requests, self.check)):
            o = pool[r % len(pool)]
            images = {v: np.stack([resize_to(o[k], hw[v]) if v in hw else o[k]])
                      for v, k in OpenpiLayout().image_keys.items()}
            out.append(own.predict(ObservationBatch(instructions=[o["prompt"]], images=images,
                                                    state=o["observation/state"][None], episode_ids=["openpi/0"],
                                                    steps=np.array([r * self.replan_steps])))[0])
        return out + [None] * (requests - len(out))


def drive(port: int, key: str, clients: int, requests: int, size: int, seed: int, ref: Reference) -> dict:
    """``clients`` openpi clients at once, ``requests`` each; latency of every request."""
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    latencies: list[list[float]] = [[] for _ in range(clients)]
    errors = [0] * clients
    barrier = threading.Barrier(clients + 1)
    pools = [ref.pool(np.random.default_rng(seed * 1000 + c), size, c) for c in range(clients)]
    wants = [ref.answers(pool, requests) for pool in pools]  # before the clock starts

    def run(c: int) -> None:
        pool, want = pools[c], wants[c]
        policy = WebsocketClientPolicy("127.0.0.1", port, api_key=key)
        barrier.wait()
        for r in range(requests):
            t0 = time.perf_counter()
            try:
                got = policy.infer(pool[r % len(pool)])["actions"]
                ok = (np.array_equal(got, want[r]) if want[r] is not None
                      else got.ndim == 2 and bool(np.isfinite(got).all()))
            except Exception:  # counted, the run goes on
                ok = False
            latencies[c].append(time.perf_counter() - t0)
            errors[c] += not ok

    threads = [threading.Thread(target=run, args=(c,), daemon=True) for c in range(clients)]
    for t in threads:
        t.start()
    barrier.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join(timeout=600)
    wall = time.perf_counter() - t0
    flat = sorted(x for per in latencies for x in per)
    n = len(flat)
    return {"clients": clients, "requests": n, "wall_s": round(wall, 3), "requests_per_s": round(n / wall, 1),
            "p50_ms": round(1000 * statistics.median(flat), 2),
            "p99_ms": round(1000 * flat[min(n - 1, int(0.99 * n))], 2), "errors": sum(errors),
            "unfinished_clients": sum(t.is_alive() for t in threads)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/bench/serve-load", help="writes OUT.json and OUT.md")
    ap.add_argument("--clients", type=int, nargs="+", default=[1, 4, 16])
    ap.add_argument("--requests", type=int, default=200, help="requests per client at each concurrency")
    ap.add_argument("--soak", type=int, default=10_000, help="requests of the memory soak (over 4 clients)")
    ap.add_argument("--image-size", type=int, default=224, help="px of each of the two views (openpi's LIBERO: 224)")
    ap.add_argument("--policy", default="wamcore.serve.echo:echo_policy",
                    help="what wamcore serve serves: module:factory, or a deploy export / checkpoint folder")
    ap.add_argument("--replan-steps", type=int, default=8,
                    help="a folder --policy: actions each client executes per chunk (wamcore serve --replan-steps)")
    ap.add_argument("--check", type=int, default=20,
                    help="a folder --policy: answers per client compared with the in-process policy")
    args = ap.parse_args()
    ref = Reference(args.policy, args.replan_steps, args.check)

    key = os.urandom(16).hex()
    with tempfile.TemporaryDirectory() as tmp:
        key_file = Path(tmp, "key")
        key_file.write_text(key)
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
        extra = ["--replan-steps", str(args.replan_steps)] if ref.learned else []
        server = subprocess.Popen([sys.executable, "-m", "wamcore.cli.main", "-q", "serve", "--policy", args.policy,
                                   "--port", "0", "--api-key-file", str(key_file), *extra],
                                  stdout=subprocess.PIPE, text=True, env=env)
        try:
            line = server.stdout.readline()
            port = int(line.split(" on ws://127.0.0.1:")[1].split()[0])
            rss_start = _rss_mib(server.pid)
            rows = [drive(port, key, c, args.requests, args.image_size, seed=c, ref=ref) for c in args.clients]
            warm = drive(port, key, 4, max(1, min(250, args.soak // 8)), args.image_size, seed=99,
                         ref=ref)  # allocator pools settle before the soak
            rss_before = _rss_mib(server.pid)
            soak = drive(port, key, 4, args.soak // 4, args.image_size, seed=7, ref=ref)
            rss_after = _rss_mib(server.pid)
        finally:
            server.terminate()
            server.wait(timeout=30)
    result = {
        "command": "nice -n 19 python benchmarks/serve_load.py " + " ".join(sys.argv[1:]),
        "policy": args.policy, "image_size": args.image_size, "requests_per_client": args.requests,
        "replan_steps": args.replan_steps if ref.learned else None,
        "checked_answers_per_client": args.check if ref.learned else "all",
        "rows": rows, "warm_up": warm, "soak": soak,
        "server_rss_mib": {"start": round(rss_start, 1), "before_soak": round(rss_before, 1),
                           "after_soak": round(rss_after, 1), "growth": round(rss_after - rss_before, 1)},
        "machine": {"cpus": os.cpu_count(), "load_average": [round(x, 2) for x in os.getloadavg()],
                    "python": platform.python_version(), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())},
    }
    lines = ["# wamcore serve under load (openpi protocol, API key on, loopback)", "",
             f"`{result['command']}`; policy `{args.policy}` (answers checked exactly"
             f"{f': the first {args.check} of each client, against the in-process policy' if ref.learned else ''}), "
             f"two {args.image_size} px views "
             f"+ 8-D state + prompt per request; {result['machine']['cpus']} CPUs, load average "
             f"{result['machine']['load_average']} at the end, {result['machine']['date']}.", "",
             "| concurrent openpi clients | requests | requests/s | p50 ms | p99 ms | errors |",
             "|---:|---:|---:|---:|---:|---:|"]
    for r in rows + [dict(soak, clients=f"{soak['clients']} (soak)")]:
        lines.append(f"| {r['clients']} | {r['requests']} | {r['requests_per_s']} | {r['p50_ms']} | {r['p99_ms']} | "
                     f"{r['errors']} |")
    m = result["server_rss_mib"]
    lines += ["", f"Server RSS: {m['start']} MiB at start, {m['before_soak']} MiB before the {soak['requests']}-request "
              f"soak, {m['after_soak']} MiB after it (growth {m['growth']:+.1f} MiB).", ""]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    out.with_suffix(".md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
