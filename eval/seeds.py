"""Statistics over independently trained seeds of a lab benchmark (numpy / scipy only, no JAX).

A claim about a learned policy should hold over the training seed, not only over the episodes of one run.
``jaxnav eval lab --vanilla DIR DIR ...`` loads every run directory as its own method (``vanilla_seed<k>``,
``info["group"] = "vanilla"``, ``info["seed"] = k``); each member is summarised over the lab's episodes as usual
(:func:`eval.metrics.summarize`), and this module treats the members' summary values as a sample over seeds:
:func:`over_seeds` gives each group's mean with a 95 % Student-t interval over its seeds, and
:func:`paired_differences` compares two groups seed by seed. Every method plays the same episode keys on the same
layouts (:mod:`eval.lab`), so a per-seed difference is already paired over episodes.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import stats


def groups(results) -> dict[str, list[str]]:
    """``{group: [method names]}`` in method order; a method without ``info["group"]`` is its own group."""
    out: dict[str, list[str]] = {}
    for m in results.methods:
        out.setdefault(m["info"].get("group", m["name"]), []).append(m["name"])
    return out


def has_several_seeds(results) -> bool:
    """Whether any group holds more than one method (several independently trained seeds)."""
    return any(len(members) > 1 for members in groups(results).values())


def t_interval(values, confidence: float = 0.95) -> dict:
    """``{"value", "low", "high", "n", "kind": "seeds"}``: the mean of the finite ``values`` and its Student-t
    interval (``n - 1`` degrees of freedom); bounds NaN below two values, everything NaN without one."""
    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], np.float64)
    n = int(x.size)
    mean = float(x.mean()) if n else math.nan
    half = math.nan
    if n >= 2:
        half = float(stats.t.ppf(0.5 + confidence / 2, n - 1) * x.std(ddof=1) / math.sqrt(n))
    return {"value": mean, "low": mean - half, "high": mean + half, "n": n, "kind": "seeds"}


def _finite(value) -> bool:
    return value is not None and math.isfinite(float(value))


def _per_seed(results, members: list[str], scope: str, metric: str) -> dict:
    """``{seed: value}`` of the members that carry a training seed and a finite value of ``metric``."""
    info = {m["name"]: m["info"] for m in results.methods}
    out = {}
    for name in members:
        entry = results.summary[name].get(scope, {}).get(metric)
        if "seed" in info[name] and entry is not None and _finite(entry.get("value")):
            out[int(info[name]["seed"])] = float(entry["value"])
    return out


def _metric_names(results, members: list[str], scope: str) -> list[str]:
    names: dict[str, None] = {}
    for name in members:
        names.update(dict.fromkeys(results.summary[name].get(scope, {})))
    return list(names)


def over_seeds(results, scope: str = "all", metrics=None, confidence: float = 0.95) -> dict:
    """``{group: {metric: {"value", "low", "high", "n", "kind", "per_seed"}}}`` for summary scope ``scope``.

    A group of several members: the mean of the members' summary values over the seeds where it is finite, a
    Student-t interval over them, ``n`` = those seeds, ``kind`` ``"seeds"``. A group of one member (one run, or a
    scripted method): that member's own entry over episodes unchanged (its ``n`` and ``kind``). ``per_seed``:
    ``{training seed: value}`` (empty for scripted methods). ``metrics``: default every metric summarised.
    """
    out = {}
    for group, members in groups(results).items():
        out[group] = {}
        for metric in metrics or _metric_names(results, members, scope):
            per_seed = _per_seed(results, members, scope, metric)
            if len(members) == 1:
                entry = results.summary[members[0]].get(scope, {}).get(metric)
                if entry is None:
                    continue
                out[group][metric] = {**entry, "per_seed": per_seed}
            else:
                out[group][metric] = {**t_interval(per_seed.values(), confidence), "per_seed": per_seed}
    return out


def paired_differences(results, a: str, b: str, scope: str = "all", metrics=(), confidence: float = 0.95) -> dict:
    """``{metric: {"value", "low", "high", "n", "kind": "seeds", "paired_on", "per_seed"}}``: group ``a`` minus
    group ``b``.

    What is paired: each seed's summary value of ``metric`` over the same episodes (every lab method plays the
    same episode keys on the same layouts). When ``b`` has several members, ``a``'s seed ``k`` is paired with
    ``b``'s seed ``k`` (contextual seed ``k`` was fine-tuned from vanilla seed ``k``), over the seeds both have
    with finite values (``paired_on`` ``"seed"``); when ``b`` has one member (DWA, or a single run), each of
    ``a``'s seeds is compared with ``b``'s single value (``paired_on`` ``"single"``), whose own episode interval
    is not carried into the result. ``value``: the mean difference; ``low`` / ``high``: its Student-t interval
    over the ``n`` paired seeds; ``per_seed``: ``{seed: difference}``.
    """
    members = groups(results)
    for name in (a, b):
        if name not in members:
            raise ValueError(f"no method group {name!r}; have {sorted(members)}")
    out = {}
    for metric in metrics:
        mine = _per_seed(results, members[a], scope, metric)
        if len(members[b]) == 1:
            entry = results.summary[members[b][0]].get(scope, {}).get(metric) or {}
            base = float(entry["value"]) if _finite(entry.get("value")) else math.nan
            diffs = {seed: value - base for seed, value in mine.items() if math.isfinite(base)}
            paired_on = "single"
        else:
            theirs = _per_seed(results, members[b], scope, metric)
            diffs = {seed: mine[seed] - theirs[seed] for seed in mine if seed in theirs}
            paired_on = "seed"
        out[metric] = {**t_interval(diffs.values(), confidence), "paired_on": paired_on, "per_seed": diffs}
    return out


SWEEP_METRICS = ("success_rate", "collision_rate", "timeout_rate", "danger_frequency")


def sweep_groups(results: list[dict]) -> dict[str, list[dict]]:
    """A sweep's runs (``results.json``'s ``results``) by group, in run order: the variant's name, the swept values
    (``kl.weight=0, ...``) of a grid or random sweep, or ``"runs"`` for a sweep of seeds alone."""
    out: dict[str, list[dict]] = {}
    for run in results:
        values = ", ".join(f"{k}={v:g}" for k, v in (run.get("values") or {}).items())
        out.setdefault(run.get("variant") or values or "runs", []).append(run)
    return out


def _sweep_values(run: dict) -> dict[str, float]:
    """A run's test metrics (:data:`SWEEP_METRICS`), its generic model's test success, and every fine-tuning stage's
    policy shift (``shift_kl[stage]``, ``agreement[stage]``: KL from the stage's start model to its end model and
    their greedy agreement on the stage's validation states)."""
    values = {m: run["test"].get(m) for m in SWEEP_METRICS if m in run["test"]}
    for record in run["stages"]:
        if record["stage"] == 0 and "test" in record:
            values[f"success_rate[{record['name']}]"] = record["test"].get("success_rate")
        for key in ("shift_kl", "agreement"):
            if key in record:
                values[f"{key}[{record['name']}]"] = record[key]
    return {k: float(v) for k, v in values.items() if v is not None}


def sweep_over_seeds(results: list[dict], reference: str = "contextual", confidence: float = 0.95) -> dict:
    """Every group of a sweep over its seeds: ``{"groups": {group: {value: t interval + per_seed}}, "paired":
    {"<group>-<reference>": {value: ...}}}``. Values: :func:`_sweep_values`. ``paired``: each other group minus
    ``reference`` seed by seed (same seed, so the same generic model and episodes), where ``reference`` is a group."""
    by_group = {g: {int(r["seed"]): _sweep_values(r) for r in runs} for g, runs in sweep_groups(results).items()}
    keys = list(dict.fromkeys(k for seeds in by_group.values() for values in seeds.values() for k in values))

    def column(group, key):
        return {s: v[key] for s, v in by_group[group].items() if key in v and math.isfinite(v[key])}

    groups = {
        g: {k: {**t_interval(column(g, k).values(), confidence), "per_seed": column(g, k)} for k in keys}
        for g in by_group
    }
    paired = {}
    if reference in by_group:
        for g in by_group:
            if g == reference:
                continue
            paired[f"{g}-{reference}"] = {}
            for k in keys:
                mine, theirs = column(g, k), column(reference, k)
                diffs = {s: mine[s] - theirs[s] for s in mine if s in theirs}
                paired[f"{g}-{reference}"][k] = {**t_interval(diffs.values(), confidence), "per_seed": diffs}
    return {"groups": groups, "paired": paired, "reference": reference}


def sweep_markdown(summary: dict, digits: int = 3) -> str:
    """:func:`sweep_over_seeds` as Markdown: one row per group (mean [95 % t interval], n seeds), then the paired
    differences against the reference group."""

    def cell(entry):
        if entry["n"] == 0:
            return "-"
        text = f"{entry['value']:.{digits}f}"
        if entry["n"] >= 2:
            text += f" [{entry['low']:.{digits}f}, {entry['high']:.{digits}f}]"
        return text

    def table(rows: dict, head: str) -> list[str]:
        keys = list(dict.fromkeys(k for row in rows.values() for k in row))
        lines = [f"| {head} | seeds | " + " | ".join(keys) + " |", "|---|---:|" + "---:|" * len(keys)]
        for name, row in rows.items():
            n = max((e["n"] for e in row.values()), default=0)
            lines.append(f"| {name} | {n} | " + " | ".join(cell(row[k]) if k in row else "-" for k in keys) + " |")
        return lines

    lines = [
        "Over training seeds: mean [95 % Student-t interval]; test metrics, the generic model's test success,",
        "and each fine-tuning stage's policy shift (KL from its start model, greedy agreement).",
        "",
    ]
    lines += table(summary["groups"], "group")
    if summary["paired"]:
        lines += ["", f"Paired by seed, minus {summary['reference']}:", ""]
        lines += table(summary["paired"], "difference")
    return "\n".join(lines) + "\n"
