"""Pictures for a run's report: training-loss curves and a PCA view of DINOv3 features."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    return plt


def plot_losses(metrics_files: dict[str, Path], out: Path) -> Path:
    """One panel per stage, every loss term of its metrics.jsonl against the step."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(metrics_files), figsize=(5.5 * len(metrics_files), 3.6), squeeze=False)
    for ax, (stage, path) in zip(axes[0], metrics_files.items()):
        rows = [json.loads(x) for x in Path(path).read_text().splitlines() if x.strip()]
        steps = [r["step"] for r in rows]
        for key in [k for k in rows[0] if k not in ("step", "grad_norm", "lr", "seconds")]:
            vals = [r[key] for r in rows]
            if any(v > 0 for v in vals):
                ax.plot(steps, vals, label=key)
        ax.set_yscale("log")
        ax.set_xlabel("step")
        ax.set_title(stage)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def pca_colours(features: list[np.ndarray]) -> list[np.ndarray]:
    """Project patch features (K, d) of several frames onto the first three principal
    components of all of them together, scaled to [0, 1], as (sqrt K, sqrt K, 3) images."""
    stacked = np.concatenate(features, axis=0).astype(np.float64)
    mean = stacked.mean(0, keepdims=True)
    _, _, vt = np.linalg.svd(stacked - mean, full_matrices=False)
    proj = (stacked - mean) @ vt[:3].T
    lo, hi = np.percentile(proj, 1, axis=0), np.percentile(proj, 99, axis=0)
    proj = np.clip((proj - lo) / np.maximum(hi - lo, 1e-8), 0, 1)
    side = int(round(np.sqrt(features[0].shape[0])))
    out, start = [], 0
    for f in features:
        out.append(proj[start : start + f.shape[0]].reshape(side, side, 3))
        start += f.shape[0]
    return out


def plot_feature_pca(frame: np.ndarray, future: np.ndarray, h_t: np.ndarray, h_future: np.ndarray,
                     h_hat: np.ndarray, out: Path, title: str = "") -> Path:
    """Observed frames and PCA colourings of h_t, the true h_{t+Delta} and the predicted h_hat."""
    plt = _pyplot()
    pca = pca_colours([h_t, h_future, h_hat])
    err_copy = float(np.mean((h_t - h_future) ** 2))
    err_pred = float(np.mean((h_hat - h_future) ** 2))
    panels = [(frame, "o_t"), (future, "o_{t+Δ}"), (pca[0], "h_t"), (pca[1], "h_{t+Δ} (true)"),
              (pca[2], f"ĥ (predicted)\nMSE {err_pred:.4f} vs copy {err_copy:.4f}")]
    fig, axes = plt.subplots(1, len(panels), figsize=(3.0 * len(panels), 3.3))
    for ax, (img, name) in zip(axes, panels):
        ax.imshow(img, interpolation="nearest")
        ax.set_title(name, fontsize=9)
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
