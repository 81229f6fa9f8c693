"""Time one chunk of expert inference, fast (cached conditioning) against naive.

    python -m wamcore.action.benchmark --out results/expert_bench [--device cuda] [--dtype bfloat16]

Writes ``result.json`` (timings, FLOPs, the expert spec and the machine) into ``--out``.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from pathlib import Path

import torch

from wamcore.action.dit import FlowDiTExpert
from wamcore.action.flops import expert_chunk_flops
from wamcore.action.spec import FlowExpertSpec
from wamcore.io import atomic_write_json


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_expert_chunk(
    spec: FlowExpertSpec,
    batch: int = 1,
    num_context: int = 8,
    repeats: int = 3,
    device: str = "cpu",
    dtype: str = "float32",
    seed: int = 0,
) -> dict:
    """Median wall time (s) of ``sample`` for fast and naive paths, with FLOPs per path."""
    dev = torch.device(device)
    torch.manual_seed(seed)
    model = FlowDiTExpert(spec).to(dev).eval()
    g = torch.Generator(device=dev).manual_seed(seed)
    ctx = torch.randn(batch, num_context, spec.backbone_width, generator=g, device=dev)
    vis = torch.randn(batch, spec.visual_frames * spec.num_visual_tokens, spec.feature_dim, generator=g, device=dev)
    state = torch.randn(batch, spec.state_dim, generator=g, device=dev) if spec.state_dim else None
    noise = torch.randn(batch, spec.horizon, spec.action_dim, generator=g, device=dev)
    with torch.no_grad():  # move the zero-initialised layers so the output depends on every path
        for prm in model.parameters():
            prm.add_(torch.randn(prm.shape, generator=g, device=dev).to(prm.dtype) * 0.02)
    autocast = dtype != "float32"
    wall: dict[str, list[float]] = {"fast": [], "naive": []}
    cpu: dict[str, list[float]] = {"fast": [], "naive": []}
    results = {}
    # fast and naive alternate, so load from other processes hits both alike; first round is warm-up
    for r in range(repeats + 1):
        for fast in (True, False):
            name = "fast" if fast else "naive"
            with torch.autocast(dev.type, dtype=getattr(torch, dtype), enabled=autocast):
                _sync(dev)
                t0, c0 = time.perf_counter(), time.process_time()
                results[name] = model.sample(ctx, vis, state, noise=noise, fast=fast)
                _sync(dev)
                t1, c1 = time.perf_counter(), time.process_time()
            if r > 0:
                wall[name].append(t1 - t0)
                cpu[name].append(c1 - c0)
    out: dict = {}
    for name in ("fast", "naive"):
        out[name] = {"median_s": statistics.median(wall[name]), "times_s": wall[name],
                     "median_cpu_s": statistics.median(cpu[name]), "cpu_times_s": cpu[name],
                     "flops": expert_chunk_flops(spec, batch, num_context, fast=name == "fast")}
    out["speedup"] = out["naive"]["median_s"] / out["fast"]["median_s"]
    out["speedup_cpu"] = out["naive"]["median_cpu_s"] / out["fast"]["median_cpu_s"]
    out["max_abs_diff_fast_naive"] = float((results["fast"] - results["naive"]).abs().max())
    out["params"] = sum(p.numel() for p in model.parameters())
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="folder to write result.json into (created)")
    p.add_argument("--hidden", type=int, default=1024)
    p.add_argument("--layers", type=int, default=16)
    p.add_argument("--heads", type=int, default=16)
    p.add_argument("--horizon", type=int, default=50)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--backbone-width", type=int, default=1024)
    p.add_argument("--feature-dim", type=int, default=768)
    p.add_argument("--visual-tokens", type=int, default=256)
    p.add_argument("--routing", choices=["alternate", "concat"], default="alternate")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--context", type=int, default=8)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", choices=["float32", "bfloat16", "float16"], default="float32")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    spec = FlowExpertSpec(hidden=a.hidden, layers=a.layers, heads=a.heads, horizon=a.horizon,
                          num_integration_steps=a.steps, backbone_width=a.backbone_width,
                          feature_dim=a.feature_dim, num_visual_tokens=a.visual_tokens,
                          condition_routing=a.routing)
    res = time_expert_chunk(spec, a.batch, a.context, a.repeats, a.device, a.dtype)
    record = {
        "spec": spec.model_dump(mode="json"),
        "run": {"batch": a.batch, "context": a.context, "repeats": a.repeats, "device": a.device,
                "dtype": a.dtype, "threads": torch.get_num_threads(), "torch": torch.__version__,
                "machine": platform.processor() or platform.machine(),
                "gpu": torch.cuda.get_device_name() if a.device.startswith("cuda") else None},
        "result": res,
    }
    atomic_write_json(Path(a.out) / "result.json", record)
    f, n = res["fast"], res["naive"]
    print(f"{'path':6} {'wall s':>8} {'cpu s':>8} {'GFLOP':>8}")
    for name, r in (("fast", f), ("naive", n)):
        print(f"{name:6} {r['median_s']:8.3f} {r['median_cpu_s']:8.3f} {r['flops']['total'] / 1e9:8.2f}")
    print(f"speedup {res['speedup']:.2f}x wall, {res['speedup_cpu']:.2f}x cpu, max |fast - naive| {res['max_abs_diff_fast_naive']:.2e}, "
          f"params {res['params'] / 1e6:.1f}M")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
