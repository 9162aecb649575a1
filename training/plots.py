"""Training curves from a run's ``metrics.jsonl`` (matplotlib, written as PNG)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _series(entries, key, x_key="episodes", offset=0.0):
    points = [(e[x_key] + offset, e[key]) for e in entries if key in e and e[key] is not None]
    return (
        (np.array([p[0] for p in points]), np.array([p[1] for p in points])) if points else (np.array([]), np.array([]))
    )


def _x_key(rl: list[dict]) -> tuple[str, str]:
    """``(key, label)`` of the x axis: env steps for the parallel learner (its entries count ``episodes_ended``),
    else episodes."""
    if rl and all("env_steps" in e and "episodes_ended" in e for e in rl):
        return "env_steps", "RL env steps"
    return "episodes", "RL episodes"


def plot_curves(entries: list[dict], path, title: str = "training") -> Path:
    """Four panels against RL episodes (env steps for the parallel learner): outcome rates (train and val),
    navigation time, loss, epsilon."""
    rl = [e for e in entries if e.get("phase") == "rl"]
    x_key, x_label = _x_key(rl)
    _series_x = lambda entries, key: _series(entries, key, x_key)  # noqa: E731
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), constrained_layout=True)
    ax = axes[0, 0]
    for key, label, colour in (
        ("train_success", "train success", "tab:green"),
        ("train_collision", "train collision", "tab:red"),
        ("train_timeout", "train timeout", "tab:gray"),
    ):
        x, y = _series_x(rl, key)
        ax.plot(x, y, color=colour, alpha=0.35, lw=1, label=label)
    for key, label, colour in (
        ("val_success_rate", "val success", "tab:green"),
        ("val_collision_rate", "val collision", "tab:red"),
    ):
        x, y = _series_x(rl, key)
        ax.plot(x, y, "o-", color=colour, lw=2, label=label)
    ax.set(xlabel=x_label, ylabel="rate", ylim=(-0.02, 1.02), title="outcomes")
    ax.legend(fontsize=8)
    ax = axes[0, 1]
    x, y = _series_x(rl, "train_nav_time")
    ax.plot(x, y, alpha=0.4, label="train")
    x, y = _series_x(rl, "val_nav_time")
    ax.plot(x, y, "o-", label="val")
    ax.set(xlabel=x_label, ylabel="s", title="navigation time (successful episodes)")
    ax.legend(fontsize=8)
    ax = axes[1, 0]
    x, y = _series_x(rl, "loss")
    ax.semilogy(x, np.maximum(y, 1e-8))
    ax.set(xlabel=x_label, ylabel="MSE", title="value loss")
    ax = axes[1, 1]
    x, y = _series_x(rl, "epsilon")
    ax.plot(x, y)
    ax.set(xlabel=x_label, ylabel="epsilon", title="exploration")
    fig.suptitle(title)
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_curriculum(stages: list[dict], path, title: str = "curriculum") -> Path:
    """The whole curriculum on one time axis: ``stages`` is a list of ``{"name", "entries"}`` (each stage's
    metrics entries, in order); the x axis runs over the stages' RL env steps (episodes for episodic stages) end to
    end, a dashed line and the stage's name at each boundary. Panels: training outcomes (and validation), the KL to
    the previous stage and the argmax agreement, the value loss, env steps/s."""
    fig, axes = plt.subplots(2, 2, figsize=(13, 7.5), constrained_layout=True)
    offset = 0.0
    labels = set()

    def plot(ax, entries, key, label, style="-", **kwargs):
        x, y = _series(entries, key, x_key, offset)
        if x.size:
            ax.plot(x, y, style, label=None if label in labels else label, **kwargs)
            labels.add(label)

    for stage in stages:
        rl = [e for e in stage["entries"] if e.get("phase") == "rl"]
        x_key, _ = _x_key(rl)
        for ax in axes.flat:
            ax.axvline(offset, color="k", ls="--", lw=0.8, alpha=0.5)
        axes[0, 0].text(offset, 1.0, f" {stage['name']}", va="top", fontsize=8, rotation=90)
        plot(axes[0, 0], rl, "train_success", "train success", color="tab:green", alpha=0.5, lw=1)
        plot(axes[0, 0], rl, "train_collision", "train collision", color="tab:red", alpha=0.5, lw=1)
        plot(axes[0, 0], rl, "train_timeout", "train timeout", color="tab:gray", alpha=0.5, lw=1)
        plot(axes[0, 0], rl, "val_success_rate", "val success", "o-", color="tab:green", lw=2)
        plot(axes[0, 0], rl, "val_collision_rate", "val collision", "o-", color="tab:red", lw=2)
        plot(axes[0, 1], rl, "shift_kl", "KL(P_previous || P)", color="tab:purple")
        plot(axes[1, 0], rl, "loss", "value loss", color="tab:blue")
        plot(axes[1, 1], rl, "env_steps_per_second", "env steps/s", color="tab:orange")
        offset += max((e.get(x_key, 0) for e in rl), default=0)
    axes[0, 0].set(ylabel="rate", ylim=(-0.02, 1.02), title="outcomes")
    axes[0, 1].set(ylabel="KL", title="policy shift from the previous stage's model")
    axes[1, 0].set(ylabel="MSE", title="value loss")
    if labels & {"value loss"}:
        axes[1, 0].set_yscale("log")
    axes[1, 1].set(ylabel="steps/s", title="env steps/s inside training")
    for ax in axes.flat:
        ax.set_xlabel("RL env steps (episodes for an episodic stage), stages end to end")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.suptitle(title)
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_sweep(results: list[dict], axes: list[str], path, select: str = "success_rate") -> Path:
    """One column per swept axis (or one over the named variants): the selection metric (top) and each stage's
    policy shift (bottom) against the axis value; dots are runs, the line joins the means over seeds and other
    axes."""
    metric = select.lstrip("-")
    columns = axes or (["variant"] if "variant" in results[0] else ["seed"])
    variants = list(dict.fromkeys(run.get("variant") for run in results))
    fig, grid = plt.subplots(2, len(columns), figsize=(4.2 * len(columns), 6.5), constrained_layout=True, squeeze=False)
    stage_names = [r["name"] for r in results[0]["stages"] if "shift_kl" in r]
    for column, axis in enumerate(columns):
        if axis == "variant":  # named ablations: one categorical position each
            x = np.array([variants.index(run["variant"]) for run in results], float)
        else:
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
        if axis == "variant":
            for ax in (top, bottom):
                ax.set_xticks(range(len(variants)), variants, rotation=20)
        elif len(values) > 2 and values.min() > 0 and values.max() / values.min() > 50:
            top.set_xscale("log")
            bottom.set_xscale("log")
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
