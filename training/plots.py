"""Training curves from a run's ``metrics.jsonl`` (matplotlib, written as PNG)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _series(entries, key):
    points = [(e["episodes"], e[key]) for e in entries if key in e and e[key] is not None]
    return (
        (np.array([p[0] for p in points]), np.array([p[1] for p in points])) if points else (np.array([]), np.array([]))
    )


def plot_curves(entries: list[dict], path, title: str = "training") -> Path:
    """Four panels against RL episodes: outcome rates (train and val), navigation time, loss, epsilon."""
    rl = [e for e in entries if e.get("phase") == "rl"]
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), constrained_layout=True)
    ax = axes[0, 0]
    for key, label, colour in (
        ("train_success", "train success", "tab:green"),
        ("train_collision", "train collision", "tab:red"),
        ("train_timeout", "train timeout", "tab:gray"),
    ):
        x, y = _series(rl, key)
        ax.plot(x, y, color=colour, alpha=0.35, lw=1, label=label)
    for key, label, colour in (
        ("val_success_rate", "val success", "tab:green"),
        ("val_collision_rate", "val collision", "tab:red"),
    ):
        x, y = _series(rl, key)
        ax.plot(x, y, "o-", color=colour, lw=2, label=label)
    ax.set(xlabel="RL episodes", ylabel="rate", ylim=(-0.02, 1.02), title="outcomes")
    ax.legend(fontsize=8)
    ax = axes[0, 1]
    x, y = _series(rl, "train_nav_time")
    ax.plot(x, y, alpha=0.4, label="train")
    x, y = _series(rl, "val_nav_time")
    ax.plot(x, y, "o-", label="val")
    ax.set(xlabel="RL episodes", ylabel="s", title="navigation time (successful episodes)")
    ax.legend(fontsize=8)
    ax = axes[1, 0]
    x, y = _series(rl, "loss")
    ax.semilogy(x, np.maximum(y, 1e-8))
    ax.set(xlabel="RL episodes", ylabel="MSE", title="value loss")
    ax = axes[1, 1]
    x, y = _series(rl, "epsilon")
    ax.plot(x, y)
    ax.set(xlabel="RL episodes", ylabel="epsilon", title="exploration")
    fig.suptitle(title)
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_sweep(results: list[dict], axes: list[str], path, select: str = "success_rate") -> Path:
    """One column per swept axis: the selection metric (top) and each stage's policy shift (bottom)
    against the axis value; dots are runs, the line joins the means over seeds and other axes."""
    metric = select.lstrip("-")
    columns = axes or ["seed"]
    fig, grid = plt.subplots(2, len(columns), figsize=(4.2 * len(columns), 6.5), constrained_layout=True, squeeze=False)
    stage_names = [r["name"] for r in results[0]["stages"] if "shift_kl" in r]
    for column, axis in enumerate(columns):
        x = np.array([run["seed"] if axis == "seed" else run["values"][axis] for run in results], float)
        values = np.unique(x)
        top, bottom = grid[0, column], grid[1, column]
        y = np.array([float(run["test"].get(metric, np.nan)) for run in results])
        top.plot(x, y, "o", alpha=0.5)
        top.plot(values, [np.nanmean(y[x == v]) for v in values], "-", color="tab:blue")
        top.set(xlabel=axis, ylabel=f"test {metric}", title=f"{metric} vs {axis}")
        for name in stage_names:
            kl = np.array([next(r["shift_kl"] for r in run["stages"] if r["name"] == name) for run in results])
            (line,) = bottom.plot(values, [np.mean(kl[x == v]) for v in values], "-o", label=name)
            bottom.plot(x, kl, ".", color=line.get_color(), alpha=0.4)
        bottom.set(xlabel=axis, ylabel="KL(P_start || P_end)", title="policy shift per stage")
        if stage_names:
            bottom.legend(fontsize=8)
        if len(values) > 2 and values.min() > 0 and values.max() / values.min() > 50:
            top.set_xscale("log")
            bottom.set_xscale("log")
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
