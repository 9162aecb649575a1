"""Reports of a lab (or CrowdNav) benchmark: tables, bar charts with CIs, trajectory comparisons, GIFs.

:func:`write_report` writes into one folder:

* ``report.md`` - Tables I and II (or the CrowdNav table) overall and per scenario, every number with
  its 95% interval, the paper's published values alongside, the notes (methods left out) and what
  produced it (config, seeds, commit, device); with several training seeds of a method, Tables I and II
  over seeds as well (:mod:`eval.seeds`);
* ``table_I.csv`` / ``table_II.csv`` / ``table_crowdnav.csv`` (overall), ``cases.csv`` (every case x
  method x metric), ``results.json`` (config, cases, seeds, summaries of every scope, timing, notes,
  thresholds, provenance from :mod:`jaxnav.provenance`; with several training seeds, ``over_seeds`` and
  ``paired``: see :func:`results_payload`);
* ``bars_<table>.png`` - one panel per metric, a bar per method with its CI as error bars and the
  paper's value as a marker;
* ``trajectories/<case>.png`` - the same case and seed without and with the value network (DWA vs
  DWA+SARL, as the paper's trajectory figure) plus every other method, one panel each;
* ``gifs/<method>__<case>__seed<i>.gif`` - selected episodes (:func:`envs.render.save_episode_gif`).

Trajectories and GIFs need the logs (``run_lab(..., keep_logs=True)``); without them they are
skipped with a note. :func:`load_report` reads ``results.json`` back.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from eval import lab, seeds

_SARL_PREFERENCE = ("contextual", "vanilla", "sarl")
_SEED_SCOPES = ("all", "scenario1", "scenario2")
_PAIRS = (("contextual", "vanilla"), ("contextual", "dwa"), ("vanilla", "dwa"))


def _ablation_pairs(present) -> tuple:
    """Every group that is not a lab method (a sweep's variant) against the full contextual model."""
    return tuple((group, "contextual") for group in sorted(present) if group not in lab.LAB_METHODS)


def json_safe(value):
    """JSON-safe: numpy scalars to Python, NaN / inf to None, tuples to lists."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(float(value)) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if hasattr(value, "__dataclass_fields__"):  # thresholds and other flax dataclasses
        return json_safe({k: np.asarray(getattr(value, k)) for k in value.__dataclass_fields__})
    return value


def seed_statistics(results: lab.LabResults) -> dict:
    """``{"over_seeds": {scope: ...}, "paired": {scope: {"a-b": ...}}}`` for scopes all, scenario1 and
    scenario2 (:func:`eval.seeds.over_seeds`; :func:`eval.seeds.paired_differences` of contextual - vanilla,
    contextual - dwa, vanilla - dwa and every variant - contextual, the groups present, over the metrics of Tables
    I and II)."""
    present = set(seeds.groups(results))
    keys = [key for table in ("I", "II") for key, _ in lab.TABLES[table]]
    scopes = [s for s in _SEED_SCOPES if s in lab.scopes(results)]
    return {
        "over_seeds": {scope: seeds.over_seeds(results, scope) for scope in scopes},
        "paired": {
            scope: {
                f"{a}-{b}": seeds.paired_differences(results, a, b, scope, keys)
                for a, b in _PAIRS + _ablation_pairs(present)
                if {a, b} <= present
            }
            for scope in scopes
        },
    }


def results_payload(results: lab.LabResults, provenance: dict | None = None) -> dict:
    """The JSON content of a report (everything but the logs and layouts); with several training seeds of a
    lab method, :func:`seed_statistics` too."""
    from jaxnav.provenance import provenance as current

    several = results.kind == "lab" and seeds.has_several_seeds(results)
    return json_safe(
        {
            "kind": results.kind,
            "seeds_per_case" if results.kind == "lab" else "episodes": results.seeds,
            "seed": results.seed,
            "phase": (results.config or {}).get("phase", "test"),
            "case_set": (results.config or {}).get("case_set", "lab"),
            "num_steps": results.num_steps,
            "methods": results.methods,
            "cases": [dict(c.spec()) for c in results.cases],
            "summary": results.summary,
            "timing": results.timing,
            "phases": results.phases,
            "notes": results.notes,
            "thresholds": results.thresholds,
            "config": results.config,
            "paper": lab.PAPER if results.kind == "lab" else {},
            **(seed_statistics(results) if several else {}),
            "provenance": provenance or current(),
        }
    )


def _tables(results: lab.LabResults) -> list[str]:
    return ["I", "II"] if results.kind == "lab" else ["crowdnav"]


def _write_csv(path: Path, rows) -> Path:
    with path.open("w", newline="") as handle:
        csv.writer(handle).writerows([[("" if v is None else v) for v in row] for row in rows])
    return path


def _case_rows(results: lab.LabResults) -> list[list]:
    keys = [k for t in _tables(results) for k, _ in lab.TABLES[t]]
    rows = [["scope", "method", "metric", "value", "low", "high", "n", "kind"]]
    for scope in lab.scopes(results):
        for m in results.methods:
            summary = results.summary[m["name"]].get(scope, {})
            for key in keys:
                e = summary.get(key)
                if e is not None:
                    rows.append(
                        [scope, m["name"], key, e["value"], e.get("low"), e.get("high"), e.get("n"), e.get("kind")]
                    )
    return rows


def _where(scope: str) -> str:
    return {"all": "all cases", "scenario1": lab.SCENARIOS[1], "scenario2": lab.SCENARIOS[2]}[scope]


def _markdown(results: lab.LabResults, payload: dict, extra_notes: list[str]) -> str:
    prov = payload["provenance"]
    title = "Lab benchmark (simulation)" if results.kind == "lab" else "CrowdNav circle crossing"
    lines = [f"# {title}", ""]
    if results.kind == "lab":
        lines += [
            f"{len(results.cases)} cases x {results.seeds} test seeds per case (test stream, seed "
            f"{results.seed}); 95% intervals in brackets (Wilson for rates, bootstrap for means; comfortable "
            "encounter pooled over encounters). Paper values (physical lab, 10 cases x 6 runs) are for "
            "reference only.",
            "",
        ]
    else:
        lines += [
            f"{results.seeds} test episodes (seed {results.seed}); disc. freq. and min separation with "
            "CrowdNav's conventions (pooled, no interval).",
            "",
        ]
    scopes = ["all"] + (
        [s for s in ("scenario1", "scenario2") if s in lab.scopes(results)] if results.kind == "lab" else []
    )
    for table in _tables(results):
        for scope in scopes:
            name = {
                "I": "Table I: comfort",
                "II": "Table II: success, collision, freeze, time",
                "crowdnav": "CrowdNav test metrics",
            }[table]
            lines += [f"## {name} ({_where(scope)})", "", lab.markdown_table(results, table, scope), ""]
    if "over_seeds" in payload:
        lines += [
            "## Over training seeds",
            "",
            "Each learned method's independently trained seeds, each summarised over the same episodes: the mean "
            "over seeds with a 95% Student-t interval over them (a method of one run or a scripted method: its "
            "interval over episodes, as above); `(n=k)`: only k seeds had a value.",
            "",
        ]
        for table in _tables(results):
            for scope in scopes:
                lines += [
                    f"### Table {table} over seeds ({_where(scope)})",
                    "",
                    lab.markdown_seed_table(results, table, scope),
                    "",
                ]
        if payload["paired"].get("all"):
            lines += [
                "### Paired differences over seeds (all cases)",
                "",
                "Group a minus group b on the same episodes, seed k against seed k (or against a method of one run's "
                "or DWA's single value): the mean difference over seeds, its 95% t interval and the seeds paired.",
                "",
                lab.markdown_paired_table(payload["paired"]["all"]),
                "",
            ]
    if results.kind == "lab":
        lines += [
            "## Cases",
            "",
            "| case | scenario | task | workers | description |",
            "| --- | ---: | --- | ---: | --- |",
        ]
        lines += [f"| {c.name} | {c.scenario} | {c.task} | {c.num_workers} | {c.description} |" for c in results.cases]
        lines.append("")
    lines += ["## Methods", ""]
    for m in results.methods:
        info = ", ".join(f"{k} {v}" for k, v in m["info"].items())
        lines.append(f"- **{m['label']}** (`{m['name']}`): {info}")
    notes = list(results.notes) + list(extra_notes)
    if notes:
        lines += ["", "## Notes", ""] + [f"- {n}" for n in notes]
    lines += [
        "",
        "## Timing",
        "",
        "| method | episodes | steps | compile s | run s | episodes/s |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, t in results.timing.items():
        lines.append(
            f"| {name} | {t['episodes']} | {t['num_steps']} | {t['compile_s']:.1f} | {t['run_s']:.2f} | "
            f"{t['episodes_per_s']:.1f} |"
        )
    if results.phases:
        c = results.phases
        lines += [
            "",
            f"All {c['methods']} programs compiled in {c['compile_wall_s']:.1f} s wall ({c['compile_workers']} at a time).",
        ]
    lines += [
        "",
        f"Commit {prov.get('commit')}, device {prov.get('device')}, jax {prov.get('jax')}, {prov.get('date')}.",
        "",
    ]
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------
# figures


def _figure(figsize):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=100)
    FigureCanvasAgg(fig)
    return fig


def bar_chart(results: lab.LabResults, table: str, path, scope: str = "all") -> Path:
    """One panel per metric of ``table``: a bar per method with its CI, the paper's value as a black diamond."""
    columns = lab.TABLES[table]
    rows = lab.table_rows(results, table, scope)
    fig = _figure((3.0 * len(columns) + 0.5, 3.4))
    colours = ["#7f7f7f", "#1f77b4", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b"]
    for j, (key, label) in enumerate(columns):
        ax = fig.add_subplot(1, len(columns), j + 1)
        for i, r in enumerate(rows):
            e = r[key]
            value = e["value"] if e and e["value"] is not None and np.isfinite(e["value"]) else np.nan
            low, high = (e or {}).get("low"), (e or {}).get("high")
            err = None
            if low is not None and high is not None and np.isfinite(value):
                err = [[max(value - low, 0.0)], [max(high - value, 0.0)]]
            ax.bar(
                i,
                0.0 if np.isnan(value) else value,
                yerr=err,
                color=colours[i % len(colours)],
                capsize=3,
                label=r["label"],
            )
            if key in r["paper"]:
                ax.plot(
                    i,
                    r["paper"][key],
                    marker="D",
                    color="black",
                    markersize=5,
                    linestyle="none",
                    label="paper" if i == 0 else None,
                )
        ax.set_xticks(range(len(rows)))
        ax.set_xticklabels([r["label"].replace("DWA+SARL ", "SARL\n") for r in rows], fontsize=6)
        ax.set_title(label, fontsize=9)
        if key in ("success", "collision", "frozen", "comfortable_delivery", "comfortable_encounter_rate"):
            ax.set_ylim(0.0, 1.05)
        ax.tick_params(axis="y", labelsize=7)
    fig.suptitle(
        f"{table if table != 'crowdnav' else 'CrowdNav'} ({scope}); error bars: 95% CI, diamonds: paper", fontsize=9
    )
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    return path


def _episode_path(log, e: int):
    """Robot positions ``(n + 1, 2)``, headings, worker positions ``(n + 1, N, 2)``, mask, final outcome."""
    n = max(int(np.asarray(log.active[e]).sum()), 1)
    robot = np.concatenate([np.asarray(log.robot_position[e, :n]), np.asarray(log.next_robot_position[e, n - 1 : n])])
    workers = np.asarray(log.worker_position[e, :n])
    step = np.asarray(log.worker_velocity[e, n - 1]) * float(np.asarray(log.dt[e]))
    workers = np.concatenate([workers, workers[-1:] + step[None]])
    heading = np.asarray(log.robot_heading[e, :n])
    heading = np.concatenate([heading, heading[-1:]])
    mask = np.asarray(log.worker_mask[e, :n])
    mask = np.concatenate([mask, mask[-1:]])
    code = int(np.asarray(log.outcome[e, n - 1]))
    return robot, heading, workers, mask, code


def _outcome_name(code: int) -> str:
    from envs.site import OUTCOME_NAMES

    return OUTCOME_NAMES[code] if 0 <= code < len(OUTCOME_NAMES) else str(code)


def _ordered_methods(results: lab.LabResults) -> list[str]:
    """DWA first, then the preferred SARL method, then the rest."""
    names = results.method_names()
    first = [n for n in ("dwa",) if n in names] + [n for n in _SARL_PREFERENCE if n in names][:1]
    return first + [n for n in names if n not in first]


def trajectory_comparison(results: lab.LabResults, case_index: int, seed_index: int, path) -> Path:
    """The same case and seed for every method, one panel each (DWA first, then DWA+SARL)."""
    from envs import render
    from envs import site_layout as sl

    layout = sl.unbatch(results.layouts, case_index)
    names = _ordered_methods(results)
    labels = {m["name"]: m["label"] for m in results.methods}
    width, height = (float(v) for v in np.asarray(layout.area_size))
    fig = _figure((4.2 * len(names), 4.2 * height / width + 0.6))
    e = case_index * results.seeds + seed_index
    for j, name in enumerate(names):
        log = results.logs[name]
        robot, heading, workers, mask, code = _episode_path(log, e)
        ax = fig.add_subplot(1, len(names), j + 1)
        render.draw_layout(ax, layout, legend=False, labels=False)
        trails = [robot] + [workers[mask[:, k], k] for k in range(workers.shape[1]) if mask[:, k].any()]
        render.draw_agents(
            ax,
            robot=robot[-1],
            robot_heading=heading[-1],
            robot_radius=float(np.asarray(log.robot_radius[e])),
            workers=workers[-1],
            worker_radius=np.asarray(log.worker_radius[e, 0]),
            worker_mask=mask[-1],
            trajectories=trails,
        )
        ax.plot(*np.asarray(log.goal[e, 0]), marker="*", color="gold", markersize=10, zorder=10)
        ax.set_title(f"{labels[name]}: {_outcome_name(code)} ({len(robot) - 1} steps)", fontsize=8)
    case = results.cases[case_index]
    fig.suptitle(f"{case.name}, seed {seed_index}", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def episode_gif(results: lab.LabResults, method: str, case_index: int, seed_index: int, path, stride: int = 2) -> Path:
    """One episode of ``method`` as a GIF (:func:`envs.render.save_episode_gif`)."""
    from envs import render
    from envs import site_layout as sl

    log = results.logs[method]
    e = case_index * results.seeds + seed_index
    robot, heading, workers, mask, code = _episode_path(log, e)
    case = results.cases[case_index]
    label = {m["name"]: m["label"] for m in results.methods}[method]
    return render.save_episode_gif(
        sl.unbatch(results.layouts, case_index),
        robot,
        path,
        worker_positions=workers,
        robot_headings=heading,
        worker_mask=mask,
        robot_radius=float(np.asarray(log.robot_radius[e])),
        worker_radius=np.asarray(log.worker_radius[e, 0]),
        stride=stride,
        title=f"{label}, {case.name} seed {seed_index}: {_outcome_name(code)}",
    )


def default_selection(results: lab.LabResults) -> list[int]:
    """Cases to illustrate: the first case of each scenario."""
    seen, picks = set(), []
    for i, c in enumerate(results.cases):
        if c.scenario not in seen:
            seen.add(c.scenario)
            picks.append(i)
    return picks


def write_report(
    results: lab.LabResults,
    out_dir,
    *,
    trajectory_cases=None,
    gif_cases=None,
    gif_methods=None,
    seed_index: int = 0,
    gif_stride: int = 2,
    provenance: dict | None = None,
) -> dict:
    """Write the report (see the module docstring) into ``out_dir``; returns ``{artifact: path(s)}``.

    ``trajectory_cases`` / ``gif_cases``: case indices to illustrate (default: the first case of each
    scenario; ``[]`` for none); ``gif_methods``: methods to animate (default: all).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    payload = results_payload(results, provenance)
    written: dict = {}
    extra_notes: list[str] = []
    for table in _tables(results):
        written[f"table_{table}_csv"] = _write_csv(out / f"table_{table}.csv", lab.csv_rows(results, table))
        written[f"bars_{table}"] = bar_chart(results, table, out / f"bars_{table}.png")
    if results.kind == "lab":
        written["cases_csv"] = _write_csv(out / "cases.csv", _case_rows(results))

    if results.kind == "lab" and results.cases:
        picks_traj = default_selection(results) if trajectory_cases is None else list(trajectory_cases)
        picks_gif = default_selection(results) if gif_cases is None else list(gif_cases)
        for i in picks_traj + picks_gif:
            if not 0 <= int(i) < len(results.cases):
                raise ValueError(f"case index {i} out of range (0..{len(results.cases) - 1})")
        if not 0 <= seed_index < results.seeds:
            raise ValueError(f"seed_index {seed_index} out of range (0..{results.seeds - 1})")
        if results.logs is None:
            if picks_traj or picks_gif:
                extra_notes.append("trajectory plots and GIFs skipped: the run kept no logs (keep_logs=False)")
        else:
            written["trajectories"] = [
                trajectory_comparison(
                    results, i, seed_index, out / "trajectories" / f"{results.cases[i].name}__seed{seed_index}.png"
                )
                for i in picks_traj
            ]
            methods = results.method_names() if gif_methods is None else list(gif_methods)
            unknown = [m for m in methods if m not in results.method_names()]
            if unknown:
                raise ValueError(f"gif_methods {unknown} not among the run's methods {results.method_names()}")
            written["gifs"] = [
                episode_gif(
                    results,
                    m,
                    i,
                    seed_index,
                    out / "gifs" / f"{m}__{results.cases[i].name}__seed{seed_index}.gif",
                    gif_stride,
                )
                for i in picks_gif
                for m in methods
            ]
    payload["notes"] = list(payload["notes"]) + extra_notes
    (out / "results.json").write_text(json.dumps(payload, indent=2, allow_nan=False))
    written["results_json"] = out / "results.json"
    (out / "report.md").write_text(_markdown(results, payload, extra_notes))
    written["report_md"] = out / "report.md"
    return written


def load_report(out_dir) -> dict:
    """``results.json`` of a report folder (``ValueError`` if it is missing)."""
    path = Path(out_dir) / "results.json"
    if not path.is_file():
        raise ValueError(f"{out_dir} holds no report: {path} is missing")
    return json.loads(path.read_text())
