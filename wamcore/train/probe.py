"""Held-out diagnostics of a Stage-1 world model.

- future prediction: MSE of D(h_t, z) against h_{t+Delta}, next to the copy-current
  baseline (predict h_t);
- action probe: ridge regression from z (posterior mean) to the actions executed between
  t and t+Delta, fitted on training pairs, scored on held-out pairs against predicting the
  training mean.
"""

from __future__ import annotations

import numpy as np
import torch

from wamcore.data.windows import collate


@torch.no_grad()
def _encode(model, dataset, batch_size: int = 16) -> dict[str, np.ndarray]:
    model.eval()
    zs, actions, pred_err, copy_err = [], [], [], []
    for start in range(0, len(dataset), batch_size):
        batch = collate([dataset[i] for i in range(start, min(start + batch_size, len(dataset)))])
        h_t, h_f, post, z, pred = model.posterior_and_prediction(batch, eps=None)
        zs.append(z.float().cpu().numpy())
        actions.append(batch["actions"].reshape(len(z), -1).numpy())
        pred_err.append(((pred - h_f) ** 2).mean(dim=(1, 2)).cpu().numpy())
        copy_err.append(((h_t - h_f) ** 2).mean(dim=(1, 2)).cpu().numpy())
    return {"z": np.concatenate(zs), "actions": np.concatenate(actions),
            "pred_err": np.concatenate(pred_err), "copy_err": np.concatenate(copy_err)}


def ridge_fit(x: np.ndarray, y: np.ndarray, alpha: float = 1e-2) -> tuple[np.ndarray, np.ndarray]:
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    w = np.linalg.solve(xc.T @ xc + alpha * len(x) * np.eye(x.shape[1]), xc.T @ yc)
    return w, my - mx @ w


def stage1_heldout_report(model, train_ds, val_ds, max_train: int = 512) -> dict:
    """Numbers on held-out transitions (see module doc); all errors are means per element."""
    sub = torch.utils.data.Subset(train_ds, list(range(0, len(train_ds), max(1, len(train_ds) // max_train))))
    tr, va = _encode(model, sub), _encode(model, val_ds)
    w, b = ridge_fit(tr["z"], tr["actions"])
    probe = float(((va["z"] @ w + b - va["actions"]) ** 2).mean())
    mean_baseline = float(((tr["actions"].mean(0) - va["actions"]) ** 2).mean())
    pred, copy = float(va["pred_err"].mean()), float(va["copy_err"].mean())
    return {
        "heldout_pairs": int(len(va["z"])),
        "probe_train_pairs": int(len(tr["z"])),
        "future_mse_decoder": pred,
        "future_mse_copy_current": copy,
        "decoder_beats_copy": pred < copy,
        "action_probe_mse": probe,
        "action_mean_baseline_mse": mean_baseline,
        "probe_beats_mean": probe < mean_baseline,
    }
