"""Is the latent action alive? Health reports of stage 1 and stage 2 on held-out episodes.

The KL alone cannot tell: a posterior that shifts and shrinks the same way for every sample
pays nats and carries nothing, and a decoder fed z = 0 is merely out of distribution. What
can tell is how much the posterior mean varies across samples (active units) and whether the
decoder does better with a sample's own z than with another sample's (shuffled z).

``stage1_report`` and ``stage2_report`` take tensors, so they serve the training loop, the
``wamcore learn health`` command and tests alike. Errors are mean squared errors over every
feature element ("mse"), whatever loss trained the model.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import torch

from wamcore.errors import WamcoreError

#: the variance of the posterior mean across samples above which a dimension counts as active
#: (the usual active-units measure, Burda et al. 2016)
ACTIVE_THRESHOLD = 0.01

#: LIBERO's 7-D action: which dimensions the probe's groups pool
ACTION_GROUPS = {"translation": (0, 1, 2), "rotation": (3, 4, 5), "gripper": (6,)}


class HealthError(WamcoreError, ValueError):
    """A health check that cannot be computed from what it was given; names what is missing."""


class CollapsedLatentError(WamcoreError, RuntimeError):
    """Stage 1 ended with a latent the decoder does not use; the message names the numbers."""


def shuffled_partner(episodes: Sequence[int], frames: Sequence[int], min_gap: int, seed: int = 0,
                     same_episode: bool = False) -> torch.Tensor:
    """For each sample, the index of another sample to take z from: one of a different episode
    when there are several, else a frame at least ``min_gap`` away. ``same_episode``: always a
    frame of the sample's own episode at least ``min_gap`` away (the farthest one where none
    is; -1 for a sample alone in its episode), so a z that says only which episode (or layout)
    a frame comes from gains nothing over it. Deterministic in ``seed``."""
    ep = torch.as_tensor(list(episodes))
    fr = torch.as_tensor(list(frames))
    n = len(ep)
    if n < 2:
        raise HealthError(f"a shuffled-z comparison needs at least 2 held-out pairs, got {n}")
    several = len(set(ep.tolist())) > 1 and not same_episode
    gen = torch.Generator().manual_seed(seed)
    out = torch.empty(n, dtype=torch.long)
    for i in range(n):
        mine = (ep == ep[i]) if same_episode else torch.ones(n, dtype=torch.bool)
        if same_episode and int(mine.sum()) < 2:
            out[i] = -1
            continue
        ok = (ep != ep[i]) if several else (((fr - fr[i]).abs() >= min_gap) & mine)
        cand = ok.nonzero().flatten()
        if len(cand) == 0:  # a short episode: its farthest frame
            cand = torch.where(mine, (fr - fr[i]).abs(), -1).argmax().view(1)
        out[i] = cand[torch.randint(len(cand), (1,), generator=gen)]
    if same_episode and bool((out < 0).all()):
        raise HealthError("a same-episode shuffled-z comparison needs 2 held-out pairs of one episode; every "
                          f"episode has 1 ({n} pairs of {n} episodes)")
    return out


def _mse(pred: torch.Tensor, target: torch.Tensor, token_mask: torch.Tensor | None = None) -> float:
    err = (pred.float() - target.float()).pow(2).mean(-1)  # (N, tokens)
    if token_mask is None:
        return float(err.mean())
    return float(err[token_mask].mean())


def r2_score(pred: torch.Tensor, target: torch.Tensor) -> float:
    """1 - SSE / SST pooled over every column (SST around the target's own mean)."""
    t = target.double()
    sst = (t - t.mean(0)).pow(2).sum()
    if float(sst) == 0.0:
        return float("nan")
    return float(1.0 - (pred.double() - t).pow(2).sum() / sst)


def fit_linear_probe(x: torch.Tensor, y: torch.Tensor, ridge: float = 1e-3) -> Callable[[torch.Tensor], torch.Tensor]:
    """Ridge regression y ~ [x, 1] on standardised x; returns the predictor."""
    x, y = x.double(), y.double()
    mean, std = x.mean(0), x.std(0).clamp_min(1e-8)
    xs = torch.cat([(x - mean) / std, torch.ones(len(x), 1, dtype=x.dtype)], dim=1)
    reg = ridge * len(x) * torch.eye(xs.shape[1], dtype=x.dtype)
    reg[-1, -1] = 0.0  # the intercept is not shrunk
    w = torch.linalg.solve(xs.T @ xs + reg, xs.T @ y)

    def predict(q: torch.Tensor) -> torch.Tensor:
        q = q.double()
        return torch.cat([(q - mean) / std, torch.ones(len(q), 1, dtype=q.dtype)], dim=1) @ w

    return predict


def probe_r2(z_train: torch.Tensor, actions_train: torch.Tensor, z_val: torch.Tensor,
             actions_val: torch.Tensor, groups: dict[str, tuple[int, ...]] = ACTION_GROUPS) -> dict[str, float]:
    """R² per action group of a linear probe from z to the action chunk (N, steps, d_a), fitted
    on the training pairs and scored on the held-out ones."""
    if actions_train.ndim != 3 or actions_val.ndim != 3:
        raise HealthError("probe: actions must be (pairs, steps, action_dim) chunks")
    if len(z_train) < z_train.shape[1] + 2:
        raise HealthError(f"probe: {len(z_train)} training pairs are too few to fit {z_train.shape[1]} latent dims")
    d_a = actions_train.shape[-1]
    out = {}
    for name, dims in groups.items():
        dims = tuple(d for d in dims if d < d_a)
        if not dims:
            continue
        y_tr = actions_train[:, :, list(dims)].flatten(1)
        y_va = actions_val[:, :, list(dims)].flatten(1)
        out[name] = r2_score(fit_linear_probe(z_train, y_tr)(z_val), y_va)
    return out


def stage1_report(*, mu: torch.Tensor, logvar: torch.Tensor, h_t: torch.Tensor, h_future: torch.Tensor,
                  decode: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], partner: torch.Tensor,
                  probe: dict[str, float] | None, state: dict[str, float] | None,
                  step: int, episodes: Sequence[int], partner_same_episode: torch.Tensor | None = None,
                  frames: Sequence[int] | None = None) -> dict[str, Any]:
    """The stage-1 health report of held-out pairs.

    ``mu``/``logvar``: the teacher's posterior (N, d_z); ``decode(h_t, z)``: the world decoder;
    ``partner``: the index of the sample each shuffled z comes from (``shuffled_partner``);
    ``partner_same_episode``: the same from a distant frame of the sample's own episode
    (``shuffled_partner(..., same_episode=True)``), the comparison the verdict rests on."""
    n, d = mu.shape
    kl_dim = (0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar)).mean(0)
    mean_var = mu.var(0, unbiased=False)
    active = int((mean_var > ACTIVE_THRESHOLD).sum())
    with torch.no_grad():
        preds = {"true_z": decode(h_t, mu), "zero_z": decode(h_t, torch.zeros_like(mu)),
                 "shuffled_z": decode(h_t, mu[partner]), "copy_current": h_t}
        if partner_same_episode is not None:  # over the samples that have a partner in their episode
            same = partner_same_episode >= 0
            same_true = decode(h_t[same], mu[same])
            same_shuffled = decode(h_t[same], mu[partner_same_episode[same]])
    copy_tok = (h_future.float() - h_t.float()).pow(2).mean(-1)  # (N, tokens)
    changed = copy_tok > copy_tok.median()  # where copying the current frame is wrong the most
    future = {k: _mse(p, h_future) for k, p in preds.items()}
    future_changed = {k: _mse(p, h_future, changed) for k, p in preds.items()}

    def ratio(a: float, b: float) -> float:
        return a / b if b > 0 else float("nan")

    report: dict[str, Any] = {
        "step": int(step),
        "pairs": int(n),
        "episodes": sorted({int(e) for e in episodes}),
        "latent_dim": int(d),
        "active_dims": active,
        "active_threshold": ACTIVE_THRESHOLD,
        "kl_total": float(kl_dim.sum()),
        "kl_per_dim": [round(float(v), 5) for v in kl_dim],
        "mu_variance_per_dim": [round(float(v), 5) for v in mean_var],
        "posterior_std_mean": float((0.5 * logvar).exp().mean()),
        "future_error": {**future, "metric": "mse"},
        "future_error_changed_tokens": {**future_changed, "metric": "mse",
                                        "tokens": "per sample and token, copy-current error above its median"},
        "ratios": {
            "true_over_shuffled": ratio(future["true_z"], future["shuffled_z"]),
            "true_over_copy": ratio(future["true_z"], future["copy_current"]),
            "true_over_zero": ratio(future["true_z"], future["zero_z"]),
            "changed_true_over_shuffled": ratio(future_changed["true_z"], future_changed["shuffled_z"]),
            "changed_true_over_copy": ratio(future_changed["true_z"], future_changed["copy_current"]),
        },
    }
    if partner_same_episode is not None:
        q = report["ratios"]
        hf, ch = h_future[same], changed[same]
        true_err, true_ch = _mse(same_true, hf), _mse(same_true, hf, ch)
        report["future_error"]["shuffled_z_same_episode"] = _mse(same_shuffled, hf)
        report["future_error_changed_tokens"]["shuffled_z_same_episode"] = _mse(same_shuffled, hf, ch)
        q["true_over_shuffled_same_episode"] = ratio(true_err, report["future_error"]["shuffled_z_same_episode"])
        q["changed_true_over_shuffled_same_episode"] = ratio(
            true_ch, report["future_error_changed_tokens"]["shuffled_z_same_episode"])
        report["same_episode_pairs"] = int(same.sum())
        if frames is not None:  # how far apart the same-episode partners are, in frames
            fr = torch.as_tensor(list(frames))[same]
            report["same_episode_frames_apart"] = float((fr - torch.as_tensor(list(frames))[
                partner_same_episode[same]]).abs().float().mean())
    if probe is not None:
        report["probe_r2"] = probe
    if state is not None:
        report["state_error"] = state
    return report


def stage1_line(r: dict[str, Any]) -> str:
    """The report in one line (the training log and the demo print it)."""
    q = r["ratios"]
    parts = [f"stage-1 health @ step {r['step']}: active dims {r['active_dims']}/{r['latent_dim']}",
             f"KL {r['kl_total']:.2f} nats",
             f"future MSE true/shuffled z {q['true_over_shuffled']:.2f}"
             + (f", same episode {q['true_over_shuffled_same_episode']:.2f}"
                if "true_over_shuffled_same_episode" in q else "")
             + f", true/copy-current {q['true_over_copy']:.2f}"
             f" (changed tokens {q['changed_true_over_shuffled']:.2f} / {q['changed_true_over_copy']:.2f})"]
    if "probe_r2" in r:
        parts.append("probe R² " + " ".join(f"{k} {v:.2f}" for k, v in r["probe_r2"].items()))
    if "state_error" in r:
        s = r["state_error"]
        parts.append(f"state error / zero-change {s['ratio']:.2f}")
    return "; ".join(parts)


#: the verdict's defaults (stage1.health): chosen from the committed runs (results/learn/**/
#: stage1_health.json), whose working latents score true/shuffled 0.13-0.36 and a translation
#: probe R² of 0.76-0.90, so that a few per cent better than a z the decoder ignores cannot pass
MAX_TRUE_OVER_SHUFFLED = 0.8
MIN_PROBE_R2 = 0.3
#: the probe group the verdict reads: the arm's motion (LIBERO's rotation deltas are often ~0)
PROBE_GROUP = "translation"


def collapse_reasons(r: dict[str, Any], min_active_dims: int = 2,
                     max_true_over_shuffled: float = MAX_TRUE_OVER_SHUFFLED,
                     max_true_over_shuffled_same_episode: float = MAX_TRUE_OVER_SHUFFLED,
                     min_probe_r2: float = MIN_PROBE_R2) -> list[str]:
    """Why a stage-1 report shows a latent that is not a latent action (empty: it is one).

    A z the decoder uses must beat another episode's z (``true_over_shuffled``) and, decisively,
    the z of a distant frame of the same episode (``true_over_shuffled_same_episode``): a code
    of which episode or layout a frame comes from beats the first and ties the second. The
    linear probe from z to the action chunk must explain ``min_probe_r2`` of the held-out
    translation's variance. A comparison the report lacks fails."""
    why = []
    if r["active_dims"] < min_active_dims:
        why.append(f"{r['active_dims']} of {r['latent_dim']} latent dims are active (posterior-mean variance "
                   f"across held-out samples > {r['active_threshold']}; need >= {min_active_dims})")
    q = r["ratios"]["true_over_shuffled"]
    if not q <= max_true_over_shuffled:  # nan fails too
        why.append(f"the decoder's future error with the true z is {q:.3f} x its error with a shuffled z "
                   f"of another episode (need <= {max_true_over_shuffled})")
    q = r["ratios"].get("true_over_shuffled_same_episode", math.nan)
    if not q <= max_true_over_shuffled_same_episode:
        why.append(f"the decoder's future error with the true z is {q:.3f} x its error with the z of a distant "
                   f"frame of the same episode (need <= {max_true_over_shuffled_same_episode}; near 1: z says "
                   "which episode a frame is from, not what the arm does)")
    r2 = (r.get("probe_r2") or {}).get(PROBE_GROUP, math.nan)
    if not r2 >= min_probe_r2:
        why.append(f"a linear probe from z explains R² {r2:.3f} of the held-out {PROBE_GROUP} actions "
                   f"(need >= {min_probe_r2})")
    return why


def collapse_message(r: dict[str, Any], reasons: list[str], where: str) -> str:
    return (f"{where}: stage 1 ended with a latent action the world decoder does not use: " + "; ".join(reasons)
            + f" (KL {r['kl_total']:.3f} nats). Knobs: policy.world.beta_kl (lower), policy.world.kl_free_bits "
            "(nats per dim not penalised), policy.world.lambda_state (the state term grounds z in the motion), "
            "policy.world.teacher_input, more stage1.steps; see docs/stage1.md. To keep this run anyway set "
            "stage1.health.allow_collapsed_latent: true")


def stage2_report(*, z_hat: torch.Tensor, z_star: torch.Tensor, h_t: torch.Tensor, h_future: torch.Tensor,
                  decode: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], partner: torch.Tensor,
                  step: int, episodes: Sequence[int]) -> dict[str, Any]:
    """The mapper's z_hat against the teacher's z* and the predicted subgoal against h_{t+Delta}."""
    cos = torch.nn.functional.cosine_similarity(z_hat.double(), z_star.double(), dim=-1)
    with torch.no_grad():
        preds = {"predicted": decode(h_t, z_hat), "shuffled_z": decode(h_t, z_hat[partner]),
                 "zero_z": decode(h_t, torch.zeros_like(z_hat)), "teacher_z": decode(h_t, z_star),
                 "copy_current": h_t}
    copy_tok = (h_future.float() - h_t.float()).pow(2).mean(-1)
    changed = copy_tok > copy_tok.median()
    err = {k: _mse(p, h_future) for k, p in preds.items()}
    err_changed = {k: _mse(p, h_future, changed) for k, p in preds.items()}
    return {
        "step": int(step),
        "pairs": int(len(z_hat)),
        "episodes": sorted({int(e) for e in episodes}),
        "mapper_r2": r2_score(z_hat, z_star),
        "mapper_cosine": float(cos.mean()),
        "mapper_mse": float((z_hat.double() - z_star.double()).pow(2).sum(-1).mean()),
        "subgoal_error": {**err, "metric": "mse"},
        "subgoal_error_changed_tokens": {**err_changed, "metric": "mse"},
        "ratios": {"predicted_over_copy": err["predicted"] / err["copy_current"] if err["copy_current"] else math.nan,
                   "predicted_over_shuffled": err["predicted"] / err["shuffled_z"] if err["shuffled_z"] else math.nan},
    }


def stage2_line(r: dict[str, Any]) -> str:
    e, q = r["subgoal_error"], r["ratios"]
    return (f"stage-2 health @ step {r['step']}: mapper R² {r['mapper_r2']:.2f}, cosine {r['mapper_cosine']:.2f}; "
            f"subgoal MSE predicted {e['predicted']:.4f} vs copy-current {e['copy_current']:.4f} "
            f"({q['predicted_over_copy']:.2f}x), shuffled z {e['shuffled_z']:.4f}, zero z {e['zero_z']:.4f}")
