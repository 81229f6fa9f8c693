"""Latency and peak memory of one action chunk, per stage, fast path beside naive path.

One timed chunk runs the stages of ``WorldActionPolicy.trace`` one after another with a
device synchronisation between them: backbone pass; latent mapper + world decoder; DINOv3
encode (reported apart); flow integration, fast (cached conditioning) and naive
(recomputed every step) on the same inputs and noise, their order alternating per run.
End to end is backbone + mapper/decoder + DINOv3 + flow of that path in the same run: the
stages before the flow expert are the same code for both paths.
"""

from __future__ import annotations

import logging
import os
import statistics
import time
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Any, Callable, ContextManager, Literal

import torch
from pydantic import Field, PositiveInt, model_validator

from wamcore.configs import (
    PAPER_VISION_MODEL, SHIPPED_CONFIGS_DIR, adapter_config_folder, folder_name, shipped_config_folder,
)
from wamcore.deprecation import rename_keys
from wamcore.io import atomic_write_json, atomic_write_text
from wamcore.specs import StrictModel

logger = logging.getLogger(__name__)

#: folder under a configs directory holding DINOv3's config.json (a backbone's folder is
#: named after its adapter's ``default_model``)
DINOV3_CONFIG_FOLDER = folder_name(PAPER_VISION_MODEL)
#: a LIBERO instruction (libero_10); the byte-level tokenizer makes it one token per byte
DEFAULT_INSTRUCTION = "put both the alphabet soup and the tomato sauce in the basket"

STAGES = ("backbone", "mapper_decoder", "dinov3", "flow_fast", "flow_naive", "e2e_fast", "e2e_naive")
STAGE_TITLES = {
    "backbone": "backbone pass",
    "mapper_decoder": "latent mapper + world decoder",
    "dinov3": "DINOv3 encode",
    "flow_fast": "flow integration (fast)",
    "flow_naive": "flow integration (naive)",
    "e2e_fast": "end to end (fast)",
    "e2e_naive": "end to end (naive)",
    "flow_recompute_all": "flow integration (recompute all: backbone, DINOv3, world model each step)",
}
#: with ``recompute_all``: the chunk of a policy with no prefix cache (its own end to end)
RECOMPUTE_STAGE = "flow_recompute_all"
_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


class LatencyBenchSpec(StrictModel):
    """Everything that decides a latency result; saved with it."""

    preset: Literal["tiny", "paper"] = "tiny"
    backbone: str = Field(default="qwen35", min_length=1)
    #: folder (or id) with the backbone's config.json; paper sizes only
    model: str | None = None
    #: folder with DINOv3's config.json; paper sizes only
    vision_model: str | None = None
    batch_size: PositiveInt = 1
    runs: PositiveInt = 5
    warmup: int = Field(default=1, ge=0)
    precisions: tuple[Literal["fp32", "bf16"], ...] = ("fp32",)
    compile: bool = False
    #: also time integrate_recompute_all: every step re-runs backbone, DINOv3 and world model
    recompute_all: bool = False
    device: str = "cpu"
    threads: PositiveInt | None = None
    seed: int = 0
    instruction: str = DEFAULT_INSTRUCTION
    matmul_sizes: tuple[PositiveInt, ...] = (512, 1024, 2048)
    matmul_seconds: float = Field(default=0.3, gt=0)

    @model_validator(mode="before")
    @classmethod
    def _renamed(cls, data: Any) -> Any:
        # results written before the rename say "config"
        return rename_keys(data, {"config": "preset"}, "bench")


# --------------------------------------------------------------------------- building


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _resolve_folder(given: str | None, name: str, configs_dir: str | None, flag: str) -> str:
    """``given``, else ``<configs_dir>/<name>``, else the config shipped with wamcore."""
    if given is not None:
        path = given
    elif configs_dir is not None:
        path = os.path.join(configs_dir, name)
    else:
        try:
            path = str(shipped_config_folder(name))
        except FileNotFoundError as exc:
            raise FileNotFoundError(f"{flag}: {exc}") from None
    if not os.path.isfile(os.path.join(path, "config.json")):
        raise FileNotFoundError(f"{flag}: no config.json in {path!r} (a folder holding the model's config.json)")
    return path


def recorded_name(folder: str) -> str:
    """How a result names a config folder: ``wamcore/configs/NAME`` for a shipped one (the same on
    every machine), else the folder as given."""
    try:
        rel = Path(folder).resolve().relative_to(SHIPPED_CONFIGS_DIR.resolve())
    except ValueError:
        return folder
    return f"wamcore/configs/{rel.as_posix()}"


def _portable(policy_config: dict) -> dict:
    """``policy_config`` with its model folders as :func:`recorded_name` gives them."""
    for section in ("backbone", "vision"):
        if policy_config.get(section, {}).get("model"):
            policy_config[section]["model"] = recorded_name(policy_config[section]["model"])
    return policy_config


def build_policy(spec: LatencyBenchSpec, configs_dir: str | None = None):
    """The policy of ``spec`` on its device in float32, and a description of its sources.
    Paper sizes: backbone and DINOv3 are their real architectures with random weights, from
    ``configs_dir`` (default: the configs shipped with wamcore)."""
    from wamcore.policy.model import WorldActionPolicy
    from wamcore.policy.presets import paper_policy_config, tiny_policy_config

    device = torch.device(spec.device)
    sources: dict = {}
    if spec.preset == "tiny":
        cfg = tiny_policy_config(spec.backbone, backbone={"seed": spec.seed})
        sources = {"backbone": "preset:tiny", "vision": "preset:tiny"}
    else:
        model = _resolve_folder(spec.model, adapter_config_folder(spec.backbone), configs_dir, "--model")
        dino = _resolve_folder(spec.vision_model, DINOV3_CONFIG_FOLDER, configs_dir, "--vision-model")
        cfg = paper_policy_config(
            spec.backbone, model=model,
            backbone={"weights": "random", "dtype": "float32", "seed": spec.seed},
            vision={"model": dino, "weights": "random", "seed": spec.seed},
        )
        sources = {"backbone": f"random weights, architecture of {recorded_name(model)}",
                   "vision": f"random weights, architecture of {recorded_name(dino)}"}
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(spec.seed)
        policy = WorldActionPolicy(cfg)
    # the chunk never reaches the training-only teacher and state head (411M at paper size):
    # drop them so weights and peak memory are those of the deploy graph
    policy.world.teacher = None
    policy.world.state_head = None
    policy.eval()
    policy.to(device)
    _perturb_zero_layers(policy.expert, spec.seed)
    return policy, cfg, sources


@torch.no_grad()
def _perturb_zero_layers(module: torch.nn.Module, seed: int) -> None:
    """AdaLN-Zero starts at zero, which makes every chunk equal the noise; small random
    values make the actions depend on every path (so fast vs naive is a real comparison)."""
    gen = torch.Generator().manual_seed(seed + 7)
    for p in module.parameters():
        if not bool(p.detach().any()):
            p.add_((torch.randn(p.shape, generator=gen) * 0.02).to(device=p.device, dtype=p.dtype))


def make_inputs(policy, batch_size: int, seed: int, instruction: str, device: torch.device):
    """A canonical batch (every view the adapter reads), state and the chunk's noise."""
    from wamcore.adapter import CanonicalBatch

    gen = torch.Generator().manual_seed(seed)
    size = max(policy.config.backbone.image_size, policy.encoder.image_size)
    images = {v: torch.randint(0, 256, (batch_size, size, size, 3), generator=gen, dtype=torch.uint8).to(device)
              for v in policy.adapter.supported_views}
    obs = CanonicalBatch([instruction] * batch_size, images)
    sd = policy.config.expert.state_dim
    state = torch.randn(batch_size, sd, generator=gen).to(device) if sd else None
    e = policy.config.expert
    noise = torch.randn(batch_size, e.horizon, e.action_dim, generator=gen).to(device)
    return obs, state, noise


# --------------------------------------------------------------------------- one chunk


def timed_chunk(policy, obs, state, noise, device: torch.device, naive_first: bool = False,
                counter=None, recompute_all: bool = False) -> tuple[dict[str, float], dict[str, torch.Tensor]]:
    """Seconds per stage of one chunk and the actions of both paths (and, with
    ``recompute_all``, of the no-prefix-cache reference). ``counter``, when given, is a
    callable ``counter(stage)`` returning a context manager around each stage."""
    from wamcore.adapter import MAIN_VIEW

    ctx = counter or (lambda stage: nullcontext())
    times: dict[str, float] = {}
    actions: dict[str, torch.Tensor] = {}

    def run(stage, fn):
        _sync(device)
        t0 = time.perf_counter()
        with ctx(stage):
            val = fn()
        _sync(device)
        times[stage] = times.get(stage, 0.0) + time.perf_counter() - t0
        return val

    with torch.no_grad():
        out = run("backbone", lambda: policy.backbone_pass(obs))
        z_hat = run("mapper_decoder", lambda: policy.mapper(out.latent_action_states.float()))
        h_t = run("dinov3", lambda: policy.encoder(obs.images[MAIN_VIEW]))
        h_hat = run("mapper_decoder", lambda: policy.world.decoder(h_t, z_hat))
        extra = run("dinov3", lambda: policy.extra_visual(obs)) if policy.config.expert_views else None
        for fast in ((False, True) if naive_first else (True, False)):
            name = "flow_fast" if fast else "flow_naive"
            actions[name] = run(name, lambda: policy.integrate(out, h_t, h_hat, state, noise, fast=fast, extra=extra))
        if recompute_all:
            actions[RECOMPUTE_STAGE] = run(RECOMPUTE_STAGE, lambda: policy.integrate_recompute_all(obs, state, noise))
    shared = times["backbone"] + times["mapper_decoder"] + times["dinov3"]
    times["e2e_fast"] = shared + times["flow_fast"]
    times["e2e_naive"] = shared + times["flow_naive"]
    times["sequence_length"] = float(out.tokens.shape[1])
    return times, actions


def stage_flop_counter(counted: dict[str, int]) -> Callable[[str], ContextManager]:
    """A ``counter`` for :func:`timed_chunk` that adds each stage's counted FLOPs to ``counted``."""
    from wamcore.bench.roofline import count_flops

    @contextmanager
    def count(stage: str):
        with count_flops() as res:
            yield
        counted[stage] = counted.get(stage, 0) + res.total

    return count


def _summary(xs: list[float]) -> dict:
    qs = statistics.quantiles(xs, n=10, method="inclusive") if len(xs) > 1 else [xs[0]] * 9
    return {"median_s": statistics.median(xs), "p10_s": qs[0], "p90_s": qs[8], "min_s": min(xs), "max_s": max(xs),
            "times_s": xs}


def _params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def _module_bytes(module: torch.nn.Module) -> int:
    return sum(t.numel() * t.element_size() for t in [*module.parameters(), *module.buffers()])


# --------------------------------------------------------------------------- the benchmark


def run_latency(spec: LatencyBenchSpec, configs_dir: str | None = None, progress: bool = True) -> dict:
    """Build the policy, measure every variant (precision x compile), return the result."""
    from tqdm.auto import tqdm

    from wamcore.action.flops import decoder_flops, expert_chunk_flops, mapper_flops
    from wamcore.bench.machine import PeakMemory, machine_info
    from wamcore.bench.roofline import fraction_of_peak, matmul_peak
    from wamcore.io import library_versions

    device = torch.device(spec.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: CUDA is not available on this machine")
    if spec.threads is not None:
        torch.set_num_threads(spec.threads)
    if "bf16" in spec.precisions and spec.precisions.index("bf16") < len(spec.precisions) - 1:
        raise ValueError("precisions: bf16 must come last (the policy is cast to bf16 in place)")
    t_build = time.perf_counter()
    policy, cfg, sources = build_policy(spec, configs_dir)
    build_s = time.perf_counter() - t_build
    logger.info("built the %s policy (%s) in %.1f s: %s", spec.preset, spec.backbone, build_s, sources)
    obs, state, noise = make_inputs(policy, spec.batch_size, spec.seed, spec.instruction, device)

    # matmul peaks of the precisions measured
    peaks = {p: matmul_peak(device, _DTYPES[p], spec.matmul_sizes, spec.matmul_seconds) for p in spec.precisions}
    logger.info("matmul peak: %s", ", ".join(f"{p} {v['peak_gflops']:.0f} GFLOP/s" for p, v in peaks.items()))

    # FLOPs per stage, counted on one untimed pass (the first warm-up when there is one)
    counted: dict[str, int] = {}
    counter = stage_flop_counter(counted)

    ex = cfg.expert
    n_ctx = cfg.layout.num_flow
    analytic = {
        "flow_fast": expert_chunk_flops(ex, spec.batch_size, n_ctx, fast=True)["total"],
        "flow_naive": expert_chunk_flops(ex, spec.batch_size, n_ctx, fast=False)["total"],
        "mapper_decoder": decoder_flops(cfg.world, spec.batch_size)
        + mapper_flops(cfg.mapper, spec.batch_size, cfg.layout.num_latent_action),
    }

    variants = []
    seq_len = None
    for precision in spec.precisions:
        if precision == "bf16":
            policy.to(torch.bfloat16)
        for compiled in ((False, True) if spec.compile else (False,)):
            name = precision + ("+compile" if compiled else "")
            restore = _compile(policy) if compiled else None
            autocast = (torch.autocast(device.type, dtype=torch.bfloat16) if precision == "bf16" else nullcontext())
            mem = PeakMemory(device)
            mem.reset()
            warm_s = []
            stage_names = STAGES + ((RECOMPUTE_STAGE,) if spec.recompute_all else ())
            samples: dict[str, list[float]] = {s: [] for s in stage_names}
            diffs = []
            total = spec.warmup + spec.runs + (1 if not counted and spec.warmup == 0 else 0)
            bar = tqdm(range(total), desc=f"{spec.preset}-{spec.backbone} {name}", disable=not progress)
            for i in bar:
                count_now = not counted
                with autocast:
                    t, acts = timed_chunk(policy, obs, state, noise, device, naive_first=bool(i % 2),
                                          counter=counter if count_now else None, recompute_all=spec.recompute_all)
                seq_len = int(t.pop("sequence_length"))
                if count_now or i < total - spec.runs:
                    warm_s.append(t["e2e_fast"])
                    continue
                for s in stage_names:
                    samples[s].append(t[s])
                # naive and, when run, recompute-all against fast (the JSON key predates the latter)
                diffs.append(max(float((acts["flow_fast"] - acts[k]).abs().max()) for k in acts if k != "flow_fast"))
            memory = mem.read()
            # analytic counts where wamcore.action.flops has them, counted ops elsewhere
            stage_flops = {s: analytic.get(s, counted.get(s, 0)) for s in ("backbone", "mapper_decoder", "dinov3",
                                                                           "flow_fast", "flow_naive")}
            shared = stage_flops["backbone"] + stage_flops["mapper_decoder"] + stage_flops["dinov3"]
            stage_flops["e2e_fast"] = shared + stage_flops["flow_fast"]
            stage_flops["e2e_naive"] = shared + stage_flops["flow_naive"]
            # every integration step runs the shared stages and the naive expert step
            stage_flops[RECOMPUTE_STAGE] = ex.num_integration_steps * shared + stage_flops["flow_naive"]
            if restore is not None:
                restore()
            stages = {s: _summary(samples[s]) for s in stage_names}
            peak = peaks[precision]["peak_gflops"]
            roof = {s: fraction_of_peak(stage_flops[s], stages[s]["median_s"], peak) for s in stage_names}
            ratios = {
                "flow_naive_over_fast": stages["flow_naive"]["median_s"] / stages["flow_fast"]["median_s"],
                "e2e_naive_over_fast": stages["e2e_naive"]["median_s"] / stages["e2e_fast"]["median_s"],
            }
            if spec.recompute_all:
                ratios["recompute_all_over_flow_fast"] = stages[RECOMPUTE_STAGE]["median_s"] / stages["flow_fast"]["median_s"]
                ratios["recompute_all_over_e2e_fast"] = stages[RECOMPUTE_STAGE]["median_s"] / stages["e2e_fast"]["median_s"]
            variants.append({
                "name": name,
                "precision": precision,
                "compile": compiled,
                "warmup_e2e_s": warm_s,
                "stages": stages,
                "ratios": ratios,
                "max_abs_diff_fast_naive": max(diffs),
                "memory": memory,
                "roofline": roof,
            })
    return {
        "bench": spec.model_dump(mode="json"),
        "policy_config": _portable(cfg.model_dump(mode="json")),
        "sources": sources,
        "machine": machine_info(device),
        "versions": library_versions(),
        "build_s": round(build_s, 2),
        "model": {
            "sequence_length": seq_len,
            "params": {"backbone_adapter": _params(policy.adapter), "dinov3": _params(policy.encoder),
                       "world": _params(policy.world), "mapper": _params(policy.mapper),
                       "expert": _params(policy.expert), "total": _params(policy)},
            "weights_gib": round(_module_bytes(policy) / 2**30, 3),
        },
        "flops": {"counted": counted, "analytic": analytic},
        "matmul_peak": peaks,
        "variants": variants,
    }


def _compile(policy):
    """torch.compile the flow expert's velocity and the world decoder (the repeated and the
    dense stages); returns a function undoing it."""
    expert, decoder = policy.expert, policy.world.decoder
    expert.velocity = torch.compile(expert.velocity)
    decoder.forward = torch.compile(decoder.forward)

    def restore():
        del expert.velocity
        del decoder.forward

    return restore


# --------------------------------------------------------------------------- output


def render_markdown(result: dict) -> str:
    b, m = _bench(result), result["machine"]
    lines = [
        f"# Latency: {b['preset']} preset, {b['backbone']} backbone, batch {b['batch_size']}",
        "",
        f"Device {m['device']}" + (f" ({m['gpu_name']})" if "gpu_name" in m else "")
        + f"; CPU {m['cpu_model']}, {m['cpu_affinity'] or m['cpu_count']} cores, {m['torch_threads']} torch threads; "
        f"torch {result['versions'].get('torch')}, transformers {result['versions'].get('transformers')}.",
        f"{b['runs']} timed runs after {b['warmup']} warm-up; median and p10-p90. Sequence length "
        f"{result['model']['sequence_length']}; parameters {result['model']['params']['total'] / 1e6:.1f} M.",
        "",
        "| variant | stage | median ms | p10-p90 ms | GFLOP | GFLOP/s | % of matmul peak |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for v in result["variants"]:
        for s in [s for s in (*STAGES, RECOMPUTE_STAGE) if s in v["stages"]]:
            st, r = v["stages"][s], v["roofline"][s]
            frac = r["fraction_of_peak"]
            lines.append(
                f"| {v['name']} | {STAGE_TITLES[s]} | {st['median_s'] * 1e3:.1f} | "
                f"{st['p10_s'] * 1e3:.1f}-{st['p90_s'] * 1e3:.1f} | {r['gflop']:.2f} | {r['achieved_gflops']:.1f} | "
                f"{'' if frac is None else f'{100 * frac:.1f}'} |"
            )
    lines += ["", "| variant | flow naive/fast | end-to-end naive/fast | max abs diff of the other paths from fast | peak RSS GiB |"
              + (" CUDA max alloc GiB |" if result["machine"]["device"].startswith("cuda") else ""),
              "|---|---:|---:|---:|---:|" + ("---:|" if result["machine"]["device"].startswith("cuda") else "")]
    for v in result["variants"]:
        mem = v["memory"]
        row = (f"| {v['name']} | {v['ratios']['flow_naive_over_fast']:.2f} | {v['ratios']['e2e_naive_over_fast']:.2f} | "
               f"{v['max_abs_diff_fast_naive']:.2e} | {mem['peak_rss_gib']:.2f} |")
        if "cuda_max_allocated_gib" in mem:
            row += f" {mem['cuda_max_allocated_gib']:.2f} |"
        lines.append(row)
    recompute = [v for v in result["variants"] if "recompute_all_over_flow_fast" in v["ratios"]]
    if recompute:
        lines.append("")
        lines += [f"{v['name']}: the recompute-all chunk takes {v['ratios']['recompute_all_over_flow_fast']:.2f}x the "
                  f"fast flow stage and {v['ratios']['recompute_all_over_e2e_fast']:.2f}x the fast end to end."
                  for v in recompute]
    lines += ["", "Matmul peak (best square matmul): "
              + ", ".join(f"{p}: {v['peak_gflops']:.0f} GFLOP/s" for p, v in result["matmul_peak"].items()) + "."]
    return "\n".join(lines) + "\n"


def _bench(result: dict) -> dict:
    """The ``bench`` section, with ``preset`` also for results saved when it was ``config``."""
    b = result["bench"]
    return {**b, "preset": b.get("preset", b.get("config"))}


def write_result(result: dict, out_dir: str | os.PathLike, stem: str | None = None) -> tuple[Path, Path]:
    """``<stem>.json`` and ``<stem>.md`` in ``out_dir`` (each written atomically)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    b = _bench(result)
    stem = stem or f"latency-{b['preset']}-{b['backbone']}-b{b['batch_size']}"
    js, md = out / f"{stem}.json", out / f"{stem}.md"
    atomic_write_json(js, result, sort_keys=True)
    atomic_write_text(md, render_markdown(result))
    return js, md
