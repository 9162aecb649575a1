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
