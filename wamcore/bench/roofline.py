"""Dense matmul throughput of this machine, and FLOP counts of the stages that run.

The flow expert, world decoder and latent mapper have analytic counts
(``wamcore.action.flops``). The backbone and DINOv3 are transformers models whose layer mix
(Gated-DeltaNet, M-RoPE ViT, DeepStack) is not worth re-deriving by hand: their matmul FLOPs
are counted from the ops one real pass runs (``FlopCounterMode``: every linear is
2 * rows * in * out, attention 4 * L_q * L_k * width), which is the linear-layer count
"2 * params_in_linear * tokens" plus attention, with the token counts the pass really used.
"""

from __future__ import annotations

import time
from contextlib import contextmanager

import torch


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def matmul_peak(device: torch.device, dtype: torch.dtype, sizes=(512, 1024, 2048), seconds: float = 0.3) -> dict:
    """Best sustained GFLOP/s of square (n x n) @ (n x n) over ``sizes``; each size runs
    repeatedly for about ``seconds`` after one warm-up product."""
    per_size = {}
    gen = torch.Generator(device=device).manual_seed(0)
    for n in sizes:
        a = torch.randn(n, n, generator=gen, device=device).to(dtype)
        b = torch.randn(n, n, generator=gen, device=device).to(dtype)
        with torch.inference_mode():
            torch.mm(a, b)
            _sync(device)
            reps, t0 = 0, time.perf_counter()
            while True:
                torch.mm(a, b)
                reps += 1
                if reps % 2 == 0:
                    _sync(device)
                    if time.perf_counter() - t0 >= seconds:
                        break
            elapsed = time.perf_counter() - t0
        per_size[str(n)] = round(2 * n**3 * reps / elapsed / 1e9, 2)
    return {"dtype": str(dtype).replace("torch.", ""), "gflops_by_size": per_size, "peak_gflops": max(per_size.values())}


def _cpu_sdpa_flops(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
    from torch.utils.flop_counter import sdpa_flop_count

    return sdpa_flop_count(query_shape, key_shape, value_shape)


def _linear_flops(input_shape, weight_shape, *args, out_shape=None, **kwargs) -> int:
    rows = 1
    for n in input_shape[:-1]:
        rows *= n
    return 2 * rows * weight_shape[0] * weight_shape[1]


def _registry() -> dict:
    """torch's FLOP formulas per aten op, plus those it lacks: the CPU flash-attention kernel
    (counted like sdpa), and ``aten.linear`` and ``aten.scaled_dot_product_attention``,
    which inference mode dispatches whole instead of decomposed."""
    from torch.utils.flop_counter import flop_registry, shape_wrapper

    reg = dict(flop_registry)
    op = getattr(torch.ops.aten, "_scaled_dot_product_flash_attention_for_cpu", None)
    if op is not None:
        reg[op] = shape_wrapper(_cpu_sdpa_flops)
    reg[torch.ops.aten.linear] = shape_wrapper(_linear_flops)
    reg[torch.ops.aten.scaled_dot_product_attention] = shape_wrapper(_cpu_sdpa_flops)
    return reg


class _Result:
    total = 0


@contextmanager
def count_flops():
    """``with count_flops() as c: ...``; afterwards ``c.total`` is the matmul FLOP count of
    the aten ops that ran (FlopCounterMode's formulas; its module tracker is left out, since
    it needs autograd, which inference turns off)."""
    from torch.utils._python_dispatch import TorchDispatchMode

    reg = _registry()
    res = _Result()

    class _Count(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            kwargs = kwargs or {}
            out = func(*args, **kwargs)
            fn = reg.get(func._overloadpacket)
            if fn is not None:
                res.total += int(fn(*args, **kwargs, out_val=out))
            return out

    with _Count():
        yield res


def fraction_of_peak(flops: int, seconds: float, peak_gflops: float) -> dict:
    achieved = flops / seconds / 1e9 if seconds > 0 else float("nan")
    return {"gflop": round(flops / 1e9, 3), "achieved_gflops": round(achieved, 2),
            "fraction_of_peak": round(achieved / peak_gflops, 4) if peak_gflops > 0 else None}
