"""Analytic matmul FLOPs (2 per multiply-add) of one chunk's inference, per stage.

Counts every linear layer and the two attention products (QK^T, AV); elementwise work
(norms, activations, softmax) is left out. Tests check these against
``torch.utils.flop_counter.FlopCounterMode`` on the real modules.
"""

from __future__ import annotations

from wamcore.action.spec import FlowExpertSpec
from wamcore.world.mapper import LatentMapperSpec
from wamcore.world.model import WorldModelSpec


def _linear(rows: int, d_in: int, d_out: int) -> int:
    return 2 * rows * d_in * d_out


def _attention(batch: int, n_q: int, n_k: int, width: int) -> int:
    return 2 * 2 * batch * n_q * n_k * width  # scores + weighted values


def expert_chunk_flops(
    spec: FlowExpertSpec,
    batch: int = 1,
    num_context: int = 8,
    steps: int | None = None,
    fast: bool = True,
) -> dict[str, int]:
    """FLOPs of ``FlowDiTExpert.sample`` for one chunk: condition projection, time
    modulations, the per-step action-token path, and their total."""
    steps = steps or spec.num_integration_steps
    d, b = spec.hidden, batch
    m_ctx, m_vis = num_context, spec.visual_frames * spec.num_visual_tokens
    n_tok = spec.horizon + (1 if spec.state_dim > 0 else 0)

    cond = _linear(b * m_ctx, spec.backbone_width, d) + _linear(b * m_vis, spec.feature_dim, d)
    if spec.state_dim > 0:
        cond += _linear(b, spec.state_dim, d)
    mem_len = []
    for j in range(spec.num_cross_blocks):
        m = {"context": m_ctx, "visual": m_vis, "both": m_ctx + m_vis}[spec.cross_stream(j)]
        mem_len.append(m)
        cond += _linear(b * m, d, 2 * d)

    # time conditioning: fast computes all `steps` times in one pass; naive does B rows per step
    rows = steps if fast else steps * b
    time = _linear(rows, spec.time_embed_dim, d) + _linear(rows, d, d)
    time += spec.layers * _linear(rows, d, 6 * d) + _linear(rows, d, 2 * d)

    mlp_hidden = int(d * spec.mlp_ratio)
    per_step = _linear(b * spec.horizon, spec.action_dim, d)
    j = 0
    for i in range(spec.layers):
        if spec.block_kind(i) == "cross":
            per_step += _linear(b * n_tok, d, d) * 2 + _attention(b, n_tok, mem_len[j], d)
            j += 1
        else:
            per_step += _linear(b * n_tok, d, 3 * d) + _linear(b * n_tok, d, d) + _attention(b, n_tok, n_tok, d)
        per_step += _linear(b * n_tok, d, mlp_hidden) + _linear(b * n_tok, mlp_hidden, d)
    per_step += _linear(b * spec.horizon, d, spec.action_dim)

    out = {
        "condition": cond * (1 if fast else steps),
        "time": time,
        "action_steps": per_step * steps,
    }
    out["total"] = sum(out.values())
    return out


def decoder_flops(spec: WorldModelSpec, batch: int = 1) -> int:
    """One pass of the latent world decoder D_omega(h_t, z_hat)."""
    w, k, b = spec.width, spec.num_tokens, batch
    mlp_hidden = int(w * spec.mlp_ratio)
    f = _linear(b, spec.latent_dim, w) + _linear(b, w, w) + _linear(b * k, spec.feature_dim, w)
    for _ in range(spec.depth):
        f += _linear(b, w, 6 * w)
        f += _linear(b * k, w, 3 * w) + _linear(b * k, w, w) + _attention(b, k, k, w)
        f += _linear(b * k, w, mlp_hidden) + _linear(b * k, mlp_hidden, w)
    return f + _linear(b, w, 2 * w) + _linear(b * k, w, spec.feature_dim)


def mapper_flops(spec: LatentMapperSpec, batch: int = 1, num_latent_action: int = 8) -> int:
    """One pass of the latent mapper M_rho."""
    w, b, n = spec.resolved_width, batch, num_latent_action
    f = _linear(b * n, spec.core_width, w) if w != spec.core_width else 0
    for _ in range(spec.depth):
        f += _linear(b, w, w) + _linear(b * n, w, 2 * w) + _attention(b, 1, n, w) + _linear(b, w, w)
        f += _linear(b, w, 4 * w) + _linear(b, 4 * w, w)
    return f + _linear(b, w, spec.latent_dim)
