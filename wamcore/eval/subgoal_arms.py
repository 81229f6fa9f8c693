"""What the subgoal is worth to the flow expert, on held-out recorded windows (issue 41's arms).

The deployed policy decodes its subgoal from the mapper's z_hat. Here the same expert, with the
same flow-query context, state and noise, integrates chunks with the subgoal decoded from:

- ``mapper``: z_hat, as deployed;
- ``teacher``: the frozen teacher's z* from the recorded future frame (an oracle, so an upper
  bound: if it is no better than ``mapper``, the mapper is not the bottleneck);
- ``shuffled``: z_hat of a window of another episode (the subgoal of some other motion);
- ``zero_z``: D(h_t, 0);
- ``copy_current``: h_t itself as the subgoal ("stay where you are").

Each arm's chunk is compared with the recorded one (normalised action units, masked past the
episode end), per action group. A closed-loop teacher arm is not possible (it needs the future
frame); these are open-loop numbers.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from wamcore.eval.open_loop import ACTION_GROUPS

ARMS = ("mapper", "teacher", "shuffled", "zero_z", "copy_current")


@torch.no_grad()
def subgoal_arms(policy, val_ds, *, max_pairs: int = 512, batch_size: int = 32, seed: int = 0,
                 arms: tuple[str, ...] = ARMS) -> dict[str, Any]:
    """Action and subgoal error of every arm on up to ``max_pairs`` held-out windows of
    ``val_ds`` (a stage-2 window dataset) whose future frame is valid."""
    from wamcore.adapter import MAIN_VIEW
    from wamcore.train.stages import _even, future_batches
    from wamcore.world.health import HealthError, shuffled_partner

    unknown = [a for a in arms if a not in ARMS]
    if unknown:
        raise ValueError(f"arms: unknown {unknown}; expected some of {list(ARMS)}")
    if val_ds is None or len(val_ds) == 0:
        raise HealthError("subgoal arms need held-out windows (data.val_episodes >= 1)")
    if not policy.config.condition_on_subgoal:
        raise ValueError("subgoal arms: this policy's expert does not read a subgoal "
                         "(policy.condition_on_subgoal is false, the ablation arm); every arm would be the same")
    dev = next(policy.expert.parameters()).device
    keys = ("z_hat", "z_star", "h_t", "h_f", "flow", "state", "actions", "mask", "extra")
    acc: dict[str, list] = {k: [] for k in keys}
    eps: list[int] = []
    frs: list[int] = []
    idx = _even(len(val_ds), 4 * max_pairs)
    was = policy.training
    policy.eval()
    try:
        for batch, s2, keep in future_batches(val_ds, idx, batch_size, dev, max_pairs):
            out = policy.adapter(s2.obs)
            h_t = policy.encoder(s2.obs.images[MAIN_VIEW])
            h_f = policy.encoder(s2.future_image)
            extra = policy.extra_visual(s2.obs)
            got = {"z_hat": policy.mapper(out.latent_action_states.float()),
                   "z_star": policy.world.teacher(h_t, h_f).mu, "h_t": h_t, "h_f": h_f,
                   "flow": out.flow_states.float(), "state": s2.state.float(), "actions": s2.actions.float(),
                   "mask": s2.action_mask,
                   "extra": torch.stack(extra, 1) if extra else torch.zeros(len(h_t), 0, *h_t.shape[1:])}
            for k, v in got.items():
                acc[k].append(v.cpu()[keep])
            eps.extend(int(e) for e, k in zip(batch["episode_index"], keep) if k)
            frs.extend(int(f) for f, k in zip(batch["frame_index"], keep) if k)
        if not acc["z_hat"]:
            raise HealthError("subgoal arms: no held-out window has a valid future frame (episodes shorter than Delta)")
        t = {k: torch.cat(v)[:max_pairs] for k, v in acc.items()}
        n = len(t["z_hat"])
        eps, frs = eps[:n], frs[:n]
        partner = shuffled_partner(eps, frs, min_gap=4 * int(val_ds.config.delta), seed=seed)
        a = policy.config.action
        noise = torch.randn((n, a.horizon, a.action_dim), generator=torch.Generator().manual_seed(seed))
        z_of = {"mapper": t["z_hat"], "teacher": t["z_star"], "shuffled": t["z_hat"][partner],
                "zero_z": torch.zeros_like(t["z_hat"])}
        report: dict[str, Any] = {}
        for arm in arms:
            sq = torch.zeros(a.action_dim, dtype=torch.float64)
            sub = 0.0
            count = 0
            for lo in range(0, n, batch_size):
                sl = slice(lo, lo + batch_size)
                h_t = t["h_t"][sl].to(dev)
                h_hat = h_t if arm == "copy_current" else policy.world.decoder(h_t, z_of[arm][sl].to(dev))
                extra = list(t["extra"][sl].to(dev).unbind(1))
                chunk = policy.expert.sample(t["flow"][sl].to(dev), policy.expert_visual(h_t, h_hat, extra),
                                             policy._state(t["state"][sl].to(dev)), noise=noise[sl].to(dev))
                m = t["mask"][sl].to(dev).unsqueeze(-1).float()
                sq += ((chunk.float() - t["actions"][sl].to(dev)) ** 2 * m).sum(dim=(0, 1)).double().cpu()
                count += int(m.sum())
                sub += float((h_hat.float() - t["h_f"][sl].to(dev)).pow(2).mean(dim=(1, 2)).sum())
            mse = sq / max(count, 1)
            report[arm] = {"action_mse": {g: round(float(mse[i].mean()), 6) for g, i in
                                          {**ACTION_GROUPS, "all": list(range(a.action_dim))}.items()},
                           "subgoal_mse": round(sub / n, 6)}
    finally:
        policy.train(was)
    if "mapper" in report:
        base = report["mapper"]["action_mse"]["all"]
        for arm in report:
            report[arm]["action_mse_over_mapper"] = round(report[arm]["action_mse"]["all"] / base, 4) if base else None
    return {"pairs": n, "episodes": sorted(set(eps)), "seed": seed, "units": "normalised actions", "arms": report}


def format_arms(result: dict[str, Any]) -> str:
    """A markdown table of the arms (what ``wamcore learn subgoal-arms`` prints)."""
    rows = ["| arm | action MSE (all) | translation | rotation | gripper | / mapper | subgoal MSE |",
            "|---|---:|---:|---:|---:|---:|---:|"]
    for arm, r in result["arms"].items():
        m = r["action_mse"]
        ratio = r.get("action_mse_over_mapper")
        rows.append(f"| {arm} | {m['all']:.4f} | {m['translation']:.4f} | {m['rotation']:.4f} | {m['gripper']:.4f} "
                    f"| {'' if ratio is None else f'{ratio:.2f}'} | {r['subgoal_mse']:.4f} |")
    return "\n".join(rows)


def checkpoint_subgoal_arms(path: str | Path, dataset: str | Path | None = None, val_episodes: int | None = None,
                            weights: str = "auto", **kwargs) -> dict[str, Any]:
    """:func:`subgoal_arms` of a saved stage-2 checkpoint on the held-out episodes it was trained
    beside (or ``dataset`` split as ``val_episodes``), with the weights it deploys by default."""
    from wamcore.policy.config import ConfigError
    from wamcore.train.stages import checkpoint_runner, open_checkpoint

    kind = open_checkpoint(path).kind
    if kind != "stage2":  # before anything is built
        raise ConfigError(f"{Path(path) / 'config.json'}: a {kind} checkpoint; the subgoal arms are of a stage-2 "
                          "checkpoint (a policy)")
    runner, model, _, ckpt, which = checkpoint_runner(path, dataset, val_episodes, weights)
    result = subgoal_arms(model, runner.datasets(None)[1], **kwargs)
    return {"checkpoint": str(ckpt.path), "step": ckpt.step, "weights": which, **result}
