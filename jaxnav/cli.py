"""The ``jaxnav`` command line.

Subcommands import their heavy modules lazily, so ``jaxnav --help`` is instant. The CLI is the one
place in ``jaxnav/`` allowed to reach into ``envs``/``eval`` (it is glue, not core).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from pathlib import Path

PROCESS_START = time.perf_counter()  # the lab's wall-clock report counts from here
TRAIN_PRESET, CURRICULUM_PRESET = "sarl_crowdnav", "curriculum_quick"  # the positional CONFIG's defaults


def _write_json(path: str | None, payload: dict) -> None:
    if path:
        try:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            Path(path).write_text(json.dumps(payload, indent=2))
        except OSError as error:
            raise ValueError(f"cannot write {path}: {error.strerror or error}") from None
        print(f"wrote {path}")


def _yaml_problem(error) -> str:
    """What a PyYAML error says, in one line (:func:`configs.yaml_problem`)."""
    from configs import yaml_problem

    return yaml_problem(error)


def _yaml_error_line(error) -> str | None:
    """A PyYAML error as one line naming the file, line and column; ``None`` for any other error.

    ``yaml`` is looked up, not imported: if no YAML was ever parsed, ``error`` cannot be a YAML error."""
    yaml = sys.modules.get("yaml")
    if yaml is None or not isinstance(error, yaml.YAMLError):
        return None
    mark = getattr(error, "problem_mark", None)
    if mark is None:
        return _yaml_problem(error)
    name = mark.name if mark.name and not str(mark.name).startswith("<") else "YAML text"
    return f"{name}: line {mark.line + 1}, column {mark.column + 1}: {_yaml_problem(error)}"


def _check_overrides(overrides) -> None:
    """Refuse an override whose value is not valid YAML, naming it (OmegaConf parses values as YAML)."""
    if not overrides:
        return
    import yaml
    from omegaconf import OmegaConf

    for item in overrides:
        _, sep, text = item.partition("=")
        if sep:  # a missing '=' is configs.load's error
            try:
                OmegaConf.from_dotlist([f"value={text}"])
            except yaml.YAMLError as error:
                raise ValueError(f"override {item!r}: the value is {_yaml_problem(error)}") from None


def _config_or_resume(args, default: str, what: str):
    """``(out, config)`` of a train / curriculum command: its output directory (default ``runs/<preset>``) and the
    loaded config with its overrides, or ``None`` under ``--resume`` (which takes the saved config, so no overrides)."""
    import configs

    preset, overrides = _preset_and_overrides(args, default)
    out = args.out or str(Path("runs") / Path(preset).stem)
    if args.resume and overrides:
        raise ValueError(f"--resume continues the {what} in {out} with its saved config; got overrides {overrides}")
    _check_overrides(overrides)
    return out, None if args.resume else configs.load(preset, overrides)


def _preset_and_overrides(args, default: str) -> tuple[str, list[str]]:
    """The positional ``CONFIG`` and ``OVERRIDES``. A first positional with ``=`` is an override of the default
    preset (``jaxnav train seed=1``), not a preset name (nor ignored under ``--resume``)."""
    if "=" in args.config:
        return default, [args.config, *args.overrides]
    return args.config, list(args.overrides)


@contextlib.contextmanager
def _no_empty_directory_left(path):
    """If the command fails, remove ``path`` and the parents it created for it, where they are left empty: a
    rejected config must not leave an empty output directory behind. Directories that existed are kept."""
    created = []
    directory = Path(path).absolute()
    while not directory.exists() and directory != directory.parent:
        created.append(directory)
        directory = directory.parent
    try:
        yield
    except BaseException:
        for directory in created:  # deepest first; stops at the first one that holds something
            try:
                directory.rmdir()
            except FileNotFoundError:
                continue
            except OSError:
                break
        raise


def _summary_table(title: str, summary: dict):
    from rich.table import Table

    table = Table(title=title)
    table.add_column("metric")
    table.add_column("value", justify="right")
    for key, value in summary.items():
        table.add_row(key, f"{value:.4f}" if isinstance(value, float) else str(value))
    return table


def cmd_eval(args) -> int:
    from rich.console import Console

    if args.target in EVAL_MODES:
        return EVAL_MODES[args.target](args)
    if args.target and "=" not in args.target and not Path(args.target).is_dir():
        if Path(args.target).exists():
            raise ValueError(f"{args.target} is a file, not a run directory from `jaxnav train`")
        raise ValueError(
            f"run directory {args.target} does not exist (nor is it an eval mode: {', '.join(EVAL_MODES)}, "
            "or an override key.path=value)"
        )
    if args.target and Path(args.target).is_dir():
        from eval.policy_eval import evaluate_run

        _check_overrides(args.overrides)
        result = evaluate_run(args.target, args.overrides, episodes=args.episodes, seed=args.seed)
        Console().print(
            _summary_table(
                f"{args.target} (checkpoint {result['checkpoint_step']}, {result['lookahead']} lookahead), "
                f"{result['summary']['episodes']} test episodes",
                result["summary"],
            )
        )
        _write_json(args.out, result)
        return 0

    import configs
    from eval.crowdnav_eval import evaluate_policy

    overrides = ([args.target] if args.target else []) + list(args.overrides)
    _check_overrides(overrides)
    config = configs.load(args.config, overrides)
    result = evaluate_policy(config, args.policy, episodes=args.episodes, seed=args.seed)
    Console().print(
        _summary_table(
            f"{args.policy} robot, {result['summary']['episodes']} test episodes (seed {result['seed']})",
            result["summary"],
        )
    )
    _write_json(args.out, result)
    return 0


def cmd_bench_env(args) -> int:
    from rich.console import Console
    from rich.progress import Progress
    from rich.table import Table

    from eval.throughput import bench_env
    from jaxnav.provenance import provenance

    batch_sizes = args.batch_sizes
    if any(b <= 0 for b in batch_sizes) or args.steps <= 0 or args.repeats <= 0:
        raise ValueError("batch sizes, --steps and --repeats must be positive")
    if getattr(args, "scenario", "crowdnav") == "site":
        return _bench_site_env(args)
    with Progress() as progress:
        task = progress.add_task("env steps/s", total=len(batch_sizes))
        rows = bench_env(
            batch_sizes,
            num_steps=args.steps,
            repeats=args.repeats,
            num_humans=args.humans,
            progress=lambda row: progress.advance(task),
        )
    table = Table(title=f"CrowdNav env throughput ({args.humans} ORCA crowd workers, random actions, auto-reset)")
    for column in ("batch", "steps/s", "compile s", "best run s", "episodes ended"):
        table.add_column(column, justify="right")
    for row in rows:
        table.add_row(
            str(row["batch"]),
            f"{row['steps_per_second']:,.0f}",
            f"{row['compile_s']:.1f}",
            f"{row['run_s']:.3f}",
            str(row["episodes_finished"]),
        )
    Console().print(table)
    best = max(rows, key=lambda r: r["steps_per_second"])
    print(f"best: {best['steps_per_second']:,.0f} steps/s at batch {best['batch']}")
    _write_json(args.out, {"benchmark": "env", "humans": args.humans, "rows": rows, "provenance": provenance()})
    return 0


def _obstacle_slots(text: str):
    """``--worker-obstacle-slots``: ``all`` or three counts ``S,B,C``."""
    if text == "all":
        return None
    try:
        slots = tuple(int(k) for k in text.split(","))
    except ValueError:
        slots = ()
    if len(slots) != 3 or min(slots) < 0:
        raise argparse.ArgumentTypeError(f"expected 'all' or three counts >= 0 like 4,8,4, got {text!r}")
    return slots


def _bench_site_env(args) -> int:
    """``jaxnav bench env --scenario site``: the construction-site env (envs/site.py)."""
    from rich.console import Console
    from rich.table import Table

    from eval.throughput import bench_site_env
    from jaxnav.provenance import provenance

    workers = args.workers
    if not 1 <= workers <= 4 or args.pool_size <= 0:
        raise ValueError("--workers must be in [1, 4] and --pool-size positive")
    print(f"generating {args.pool_size} feasible layouts, then timing ...", flush=True)
    rows = bench_site_env(
        args.batch_sizes,
        num_steps=args.steps,
        repeats=args.repeats,
        num_workers=workers,
        pool_size=args.pool_size,
        sensing=not args.no_sensing,
        crowd_model=args.crowd_model,
        reset_select_bytes=args.reset_select_bytes,
        worker_obstacle_slots=args.worker_obstacle_slots,
        progress=lambda row: print(f"  batch {row['batch']}: {row['steps_per_second']:,.0f} steps/s", flush=True),
    )
    model = {"orca": "ORCA", "social_force": "social-force"}[args.crowd_model]
    table = Table(
        title=f"Site env throughput ({workers} {model} workers, {rows[0]['clutter_slots']} clutter slots, "
        f"sensing {'on' if not args.no_sensing else 'off'}, random (v, omega), auto-reset from a pool of "
        f"{args.pool_size} layouts)"
    )
    for column in ("batch", "steps/s", "compile s", "best run s", "episodes ended"):
        table.add_column(column, justify="right")
    for row in rows:
        table.add_row(
            str(row["batch"]),
            f"{row['steps_per_second']:,.0f}",
            f"{row['compile_s']:.1f}",
            f"{row['run_s']:.3f}",
            str(row["episodes_finished"]),
        )
    Console().print(table)
    best = max(rows, key=lambda r: r["steps_per_second"])
    print(
        f"best: {best['steps_per_second']:,.0f} steps/s at batch {best['batch']} "
        f"(layout pool generated in {rows[0]['pool_generation_s']:.1f} s, not timed)"
    )
    _write_json(
        args.out, {"benchmark": "env", "scenario": "site", "workers": workers, "rows": rows, "provenance": provenance()}
    )
    return 0


def cmd_render_episode(args) -> int:
    """Roll a short site episode with the DWA-only planner (:func:`envs.dwa.roll_site_episode`) and save a GIF."""
    from envs import render
    from envs.dwa import roll_site_episode

    if args.steps < 1:
        raise ValueError(f"--steps must be >= 1, got {args.steps}")
    episode = roll_site_episode(task=args.task, seed=args.seed, steps=args.steps, workers=args.workers)
    title = f"{args.task}, seed {args.seed}: {episode['outcome']} after {episode['steps']} steps"
    render.save_episode_gif(
        episode["layout"],
        episode["robot_positions"],
        args.out,
        worker_positions=episode["worker_positions"],
        robot_headings=episode["robot_headings"],
        worker_mask=episode["worker_mask"],
        robot_radius=episode["robot_radius"],
        fov=episode["fov"],
        stride=args.stride,
        title=title,
    )
    print(f"wrote {args.out} ({title})")
    return 0


def cmd_train(args) -> int:
    from rich.console import Console

    from training.run import train

    out, config = _config_or_resume(args, TRAIN_PRESET, "run")
    with _no_empty_directory_left(out):
        result = train(config, out, resume=args.resume, progress=not args.quiet)
    if result.get("test"):
        Console().print(_summary_table(f"{result['config_name']}: test episodes after training", result["test"]))
    print(
        f"trained in {result['train_seconds']:.0f} s; run directory {out} (config.yaml, metrics.jsonl, "
        "checkpoints/, curves.png, results.json)"
    )
    return 0


def _value_backend_names() -> tuple[str, ...]:
    from jaxnav import value_backends  # no JAX: the registry's names only

    return value_backends.names()


def cmd_bench_policy(args) -> int:
    from rich.console import Console
    from rich.table import Table

    from eval.throughput import bench_policy
    from jaxnav.provenance import provenance

    if any(b <= 0 for b in args.batch_sizes) or args.inner <= 0 or args.repeats <= 0:
        raise ValueError("batch sizes, --inner and --repeats must be positive")
    rows = []
    for variant in args.variants:
        for dtype in args.dtypes:
            for value_backend in args.value_backends:
                rows += bench_policy(
                    args.batch_sizes,
                    variant,
                    dtype,
                    inner=args.inner,
                    repeats=args.repeats,
                    value_backend=value_backend,
                    progress=lambda row: print(
                        f"  {row['variant']} {row['dtype']} {row['value_backend']} batch "
                        f"{row['batch']}: {row['decisions_per_second']:,.0f} decisions/s",
                        flush=True,
                    ),
                )
    table = Table(title="SARL planner decisions/s (candidates + DWA mask + lookahead + argmax)")
    for column in ("variant", "dtype", "value net", "K", "batch", "decisions/s", "ms / batch", "compile s"):
        table.add_column(column, justify="right")
    for row in rows:
        table.add_row(
            row["variant"],
            row["dtype"],
            row["value_backend"],
            str(row["candidates"]),
            str(row["batch"]),
            f"{row['decisions_per_second']:,.0f}",
            f"{row['ms_per_batch']:.3f}",
            f"{row['compile_s']:.1f}",
        )
    Console().print(table)
    _write_json(args.out, {"benchmark": "policy", "rows": rows, "provenance": provenance()})
    return 0


def _run_subcommand(argv: list[str]) -> int:
    """Run ``jaxnav ARGV`` in this process through the real parser (so every option gets its default);
    a step that fails stops the caller with its exit code."""
    args = build_parser().parse_args(argv)
    code = args.func(args)
    if code:
        raise SystemExit(code)
    return code


def cmd_quickstart(args) -> int:
    """The embedded default job: a short SARL training and evaluation, the ORCA baseline, export, a runtime decision."""
    out = Path(args.out)
    if (out / "sarl").exists():
        import shutil

        print(f"replacing the previous quickstart run in {out / 'sarl'}")
        shutil.rmtree(out / "sarl")
    print(
        "1/4  train SARL on CrowdNav circle crossing (preset sarl_quickstart: IL from ORCA, then deep V-learning) ..."
    )
    _run_subcommand(["train", "sarl_quickstart", "--out", str(out / "sarl")])
    print("2/4  ORCA robot on the same 500 test episodes, for comparison ...")
    _run_subcommand(
        ["eval", "--config", "crowdnav_circle_crossing", "--policy", "orca", "--out", str(out / "orca_robot.json")]
    )
    print("3/4  export to the rover artifact and plan one decision with the numpy runtime ...")
    _run_subcommand(["export", str(out / "sarl"), "--out", str(out / "artifact")])
    from export.runtime import load_artifact

    runtime = load_artifact(out / "artifact")
    decision = runtime.plan(
        {"position": [0.0, -4.0], "goal": [0.0, 4.0], "velocity": [0.0, 0.0]},
        {"positions": [[0.5, -2.0], [-1.0, 0.0]], "velocities": [[0.0, 0.5], [0.5, 0.0]], "radii": [0.3, 0.3]},
    )
    print(
        f"     runtime command {decision.command.round(3).tolist()} (candidate {decision.index}, value "
        f"{decision.value:.3f}, {decision.admissible_count} admissible)"
    )
    print("4/4  planner decision throughput ...")
    _run_subcommand(
        [
            "bench",
            "policy",
            "--batch-sizes",
            "1",
            "256",
            "--variants",
            "holonomic81_privileged",
            "--dtypes",
            "float32",
            "--inner",
            "5",
            "--repeats",
            "2",
            "--out",
            str(out / "bench_policy.json"),
        ]
    )
    print(
        f"done: {out}/sarl holds the run (curves.png, metrics.jsonl, checkpoints/, results.json), "
        f"{out}/artifact the exported policy (weights.safetensors, manifest.json)."
    )
    return 0


def _map_outputs(args, src: Path, suffixes: tuple[str, ...]) -> Path:
    """The YAML path ``map import`` writes (the PGM and the preview PNG lie next to it), checked before the
    import: ``--out`` a folder or a ``.yaml`` path, nothing there overwritten without ``--force``, and a
    writable place (nothing is created yet, so a refused import leaves nothing behind)."""
    out = Path(args.out)
    if out.suffix.lower() in suffixes and not out.is_dir():
        if args.name:
            raise ValueError(f"--name names the files in an --out folder; --out {out} names the YAML itself")
        yaml_path = out
    elif out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is an existing file: give a folder, or a path ending in .yaml")
    else:
        yaml_path = out / f"{args.name or src.stem}.yaml"
    outputs = [yaml_path, yaml_path.with_suffix(".pgm")] + ([yaml_path.with_suffix(".png")] if args.preview else [])
    if src.exists() and any(path.exists() and path.samefile(src) for path in outputs):
        raise ValueError(f"--out {out} would overwrite the source {src}; choose another folder or --name")
    folders = [path for path in outputs if path.is_dir()]
    if folders:
        raise ValueError(f"cannot write {folders[0]}: it is a folder")
    existing = [str(path) for path in outputs if path.exists()]
    if existing and not args.force:
        raise ValueError(f"{', '.join(existing)} already exist{'s' * (len(existing) == 1)}; pass --force to overwrite")
    parent = yaml_path.parent.absolute()
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"cannot write {yaml_path}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"cannot write {yaml_path}: {parent} is not writable")
    return yaml_path


def cmd_map_import(args) -> int:
    """Import a ROS map or a point cloud, write it as a ROS map_server YAML + PGM pair."""
    from jaxnav import maps

    src = Path(args.src)
    yaml_path = _map_outputs(args, src, maps.ROS_MAP_SUFFIXES)
    options = {
        "resolution": args.resolution,
        "floor_z": args.floor_z,
        "min_height": args.min_height,
        "max_height": args.max_height,
        "min_points": args.min_points,
    }
    options = {k: v for k, v in options.items() if v is not None}
    is_ros = src.suffix.lower() in maps.ROS_MAP_SUFFIXES
    grid = maps.import_map(src, **({} if is_ros else options))
    if is_ros and options:
        print(f"note: {sorted(options)} apply to point clouds only; ignored for a ROS map")
    yaml_path, image_path = maps.write_ros_map(grid, yaml_path)
    rows, cols = grid.shape
    print(
        f"{src}: {cols} x {rows} cells at {grid.resolution:g} m, origin ({grid.origin[0]:g}, {grid.origin[1]:g}); "
        f"occupied {grid.occupied.mean():.1%}, unknown {grid.unknown.mean():.1%}"
    )
    if "floor_z" in grid.info:
        info = grid.info
        print(
            f"floor z {info['floor_z']:.3f} m ({'estimated' if info['floor_z_estimated'] else 'given'}); "
            f"cells: {info['obstacle_cells']} obstacle, {info['missing_floor_cells']} missing floor, "
            f"{info['below_floor_cells']} below floor"
        )
    print(f"wrote {yaml_path} and {image_path}")
    if args.preview:
        from envs.render import render_grid_map

        preview = yaml_path.with_suffix(".png")
        try:
            render_grid_map(grid, preview, title=str(src.name))
        except OSError as error:
            raise ValueError(f"cannot write {preview}: {error.strerror or error}") from None
        print(f"wrote {preview}")
    return 0


def cmd_render_layout(args) -> int:
    """Render one generated site layout, or a gallery of them, to a PNG."""
    import jax
    import numpy as np

    from envs import render
    from envs import site_layout as sl

    if args.gallery is not None and args.gallery < 1:
        raise ValueError(f"--gallery must be >= 1, got {args.gallery}")
    config = sl.config_from_overrides([o.split(".", 1)[1] for o in args.overrides if o.startswith("config.")])
    params = sl.params_from_overrides([o for o in args.overrides if not o.startswith("config.")])
    count = args.gallery or 1
    layouts = sl.generate_layouts(jax.random.PRNGKey(args.seed), count, params, config, feasible=not args.raw)
    feasible = np.asarray(layouts.feasible)
    placed = np.asarray(layouts.objects.mask).sum(-1)
    if args.gallery:
        titles = [
            f"#{i}: {n} objects{'' if ok else ' (INFEASIBLE)'}" for i, (n, ok) in enumerate(zip(placed, feasible))
        ]
        render.render_gallery(layouts, args.out, ncols=args.ncols, titles=titles)
    else:
        title = f"seed {args.seed}: {placed[0]} objects, {'feasible' if feasible[0] else 'INFEASIBLE'}"
        render.render_layout(sl.unbatch(layouts, 0), args.out, title=title)
    print(f"wrote {args.out} ({count} layout{'s' * (count > 1)}, {int(feasible.sum())} feasible)")
    return 0


def _site_overrides(items) -> dict:
    """``--site`` ``KEY=VALUE`` items as a (nested) dict of site-parameter overrides (OmegaConf dotlist)."""
    if not items:
        return {}
    from omegaconf import OmegaConf

    bad = [item for item in items if "=" not in item]
    if bad:
        raise ValueError(f"--site takes KEY=VALUE items, got {bad}")
    return OmegaConf.to_container(OmegaConf.from_dotlist(list(items)))


SHIPPED_POLICIES = {"vanilla": "vanilla_seed0"}
"""The lab method each shipped policy (export/policies/<name>/run) stands in for when no run is given."""


def shipped_policy(method: str) -> Path | None:
    """The run directory of the policy shipped for lab method ``method`` (``None`` if none is shipped)."""
    import export

    name = SHIPPED_POLICIES.get(method)
    run = Path(export.__file__).resolve().parent / "policies" / str(name) / "run"
    return run if name and (run / "config.yaml").is_file() else None


def cmd_eval_lab(args) -> int:
    """``jaxnav eval lab``: the paper's lab benchmark in simulation (eval/lab.py), tables and an optional report."""
    from rich.console import Console

    from eval import lab

    if args.overrides:
        raise ValueError(f"jaxnav eval lab takes no positional arguments, got {args.overrides}")
    failures_dir = getattr(args, "failures", None)
    started = time.perf_counter()
    runs, variants = {"vanilla": args.vanilla, "contextual": args.contextual, "ppo": args.ppo}, None
    if args.vanilla is None and not args.sweep and "vanilla" in args.methods and shipped_policy("vanilla"):
        runs["vanilla"] = str(shipped_policy("vanilla"))
        print(f"vanilla: the shipped policy {runs['vanilla']} (give --vanilla RUN_DIR for another)", flush=True)
    if args.sweep:
        if args.vanilla or args.contextual:
            raise ValueError("--sweep gives the vanilla and contextual models; leave out --vanilla / --contextual")
        swept, variants = lab.sweep_runs(args.sweep)
        runs.update(swept)
    results = lab.run_job(
        args.methods,
        runs,
        variants=variants,
        case_names=args.cases,
        case_set=args.case_set,
        base=_site_overrides(args.site),
        lookahead=args.lookahead,
        num_steps=args.steps,
        seeds=args.seeds,
        seed=args.seed or 0,
        chunk=args.chunk,
        keep_logs=args.report is not None or failures_dir is not None,  # trajectories, GIFs, failure causes
        compile_workers=args.compile_workers,
        log=lambda line: print(line, flush=True),
    )
    finished = time.perf_counter()
    c = results.phases
    overlap = c["compile_workers"] > 1
    rollouts = sum(t["run_s"] for t in results.timing.values())
    metrics = sum(t.get("metrics_s", 0.0) for t in results.timing.values())
    c.update(imports_s=started - PROCESS_START)
    _print_lab_tables(Console(), results, ("I", "II"))
    c["total_s"] = time.perf_counter() - PROCESS_START  # to the tables (what the JSON records); then the files
    _finish_lab(args, results)
    if failures_dir:
        from eval import failures

        written = failures.write_failure_report(results, failures_dir)
        labels = {m["name"]: m["label"] for m in results.methods}
        for name in results.method_names():
            print("failures " + failures.summary_line(written["table"], name, labels[name]))
        print(
            f"wrote the failure report into {failures_dir} (failures.md, failures.json, "
            f"{len(written['pngs'])} example trajectories, {len(written['gifs'])} GIFs)"
        )
    files_s = time.perf_counter() - PROCESS_START - c["total_s"]
    programs = c["programs"]  # methods of one architecture share a program
    build = (
        f"cases ready {c['build_cases_s']:.1f} s later while {programs} programs compiled "
        f"({c['compile_workers']} at a time) {c['compile_wall_s']:.1f} s"
        if overlap
        else f"cases ready {c['build_cases_s']:.1f} s later, {programs} programs compiled {c['compile_wall_s']:.1f} s"
    )
    print(
        f"lab benchmark: {c['total_s']:.1f} s in this process (imports {c['imports_s']:.1f} s, methods loaded "
        f"{c['load_methods_s']:.1f} s while the cases were being built, {build}, rollouts {rollouts:.1f} s and metrics {metrics:.1f} s side by side "
        f"in {c.get('rollouts_and_metrics_s', rollouts + metrics):.1f} s, tables "
        f"{c['total_s'] - (finished - PROCESS_START):.1f} s, files {files_s:.1f} s)"
    )
    return 0


def cmd_eval_crowdnav_table(args) -> int:
    """``jaxnav eval crowdnav-table RUN_DIR...``: trained runs (and the ORCA robot) on CrowdNav test episodes,
    scored with the lab's metrics code."""
    from rich.console import Console

    from eval import lab

    if not args.overrides:
        raise ValueError("jaxnav eval crowdnav-table needs at least one run directory")
    runs = {Path(r).name or str(r): r for r in args.overrides}
    env, params, methods, notes = lab.crowdnav_methods(runs, include_orca=not args.no_orca)
    for note in notes:
        print(f"note: {note}")
    if not methods:
        raise ValueError("no runs could be loaded: " + "; ".join(notes))
    results = lab.run_crowdnav(
        env, params, methods, episodes=args.episodes or 500, seed=args.seed or 0, notes=notes, progress=True
    )
    _print_lab_tables(Console(), results, ("crowdnav",))
    _finish_lab(args, results)
    return 0


def _print_lab_tables(console, results, tables) -> None:
    """The tables over episodes; Tables I and II over training seeds too when a method has several seeds."""
    from rich.table import Table

    from eval import lab, seeds

    for name in tables:
        columns = lab.TABLES[name]
        table = Table(title=f"Table {name}" if name != "crowdnav" else "CrowdNav test metrics (95% CI)")
        table.add_column("method")
        for _, label in columns:
            table.add_column(label, justify="right")
        rows = lab.table_rows(results, name)
        if any(r["paper"] for r in rows):
            table.add_column("paper", justify="right")
        for r in rows:
            cells = [lab.format_value(r[key], 3 if key == "discomfort_frequency" else 2) for key, _ in columns]
            if any(x["paper"] for x in rows):
                cells.append(" / ".join(f"{r['paper'][k]:.2f}" for k, _ in columns if k in r["paper"]) or "-")
            table.add_row(r["label"], *cells)
        console.print(table)
    if not seeds.has_several_seeds(results):
        return
    for name in [t for t in tables if t in ("I", "II")]:
        columns = lab.TABLES[name]
        table = Table(title=f"Table {name} over training seeds (mean, 95% t interval over seeds)")
        table.add_column("method")
        table.add_column("seeds", justify="right")
        for _, label in columns:
            table.add_column(label, justify="right")
        for r in lab.seed_table_rows(results, name):
            cells = [lab.format_seed_value(r[key], r["seeds"]) for key, _ in columns]
            table.add_row(r["label"], str(r["seeds"] or "-"), *cells)
        console.print(table)


def _finish_lab(args, results) -> None:
    from eval import report

    if args.out:
        _write_json(args.out, report.results_payload(results))
    if args.report:
        written = report.write_report(results, args.report)
        print(
            f"wrote the report into {args.report} ({len(written)} artifacts: report.md, tables, charts"
            f"{', trajectories, GIFs' if results.kind == 'lab' else ''})"
        )


EVAL_MODES = {"lab": cmd_eval_lab, "crowdnav-table": cmd_eval_crowdnav_table}


def cmd_eval_mjx(args) -> int:
    """``jaxnav eval mjx``: the DWA planner on the same site cases in the kinematic sim and in MJX (eval/mjx_eval.py)."""
    from rich.console import Console
    from rich.table import Table

    from eval import mjx_eval
    from jaxnav.provenance import provenance

    if args.overrides:
        raise ValueError(f"jaxnav eval mjx takes no positional arguments, got {args.overrides}")
    seed = args.seed or 0
    result, policy_name, steps = mjx_eval.run_job(
        workers=args.workers,
        pool_size=args.pool_size,
        episodes=args.episodes or 64,
        task=args.task,
        seed=seed,
        policy_run=args.policy_run,
        num_steps=args.steps,
        payloads=args.payloads,
        frictions=args.frictions,
        log=lambda line: print(line, flush=True),
    )
    columns = (
        "success",
        "collision",
        "clutter_collision",
        "timeout",
        "v_error",
        "omega_error",
        "min_gap_mean",
        "contact",
        "divergence_mean",
        "wall_seconds_incl_compile",
    )
    table = Table(
        title=f"{policy_name} planner, kinematic vs MJX, {result['cases']} cases x {steps} steps (seed {seed})"
    )
    for name in ("backend", "payload kg", "friction") + columns:
        table.add_column(name)
    for row in result["rows"]:
        table.add_row(
            row["backend"],
            str(row["payload_mass"]),
            str(row["floor_friction"]),
            *(f"{row[c]:.3f}" if c in row else "-" for c in columns),
        )
    Console().print(table)
    _write_json(
        args.out, {**result, "task": args.task, "seed": seed, "policy": policy_name, "provenance": provenance()}
    )
    return 0


EVAL_MODES["mjx"] = cmd_eval_mjx


def _add_mjx_arguments(ev) -> None:
    """Options of ``jaxnav eval mjx`` (also uses --episodes = cases, --steps, --seed, --out)."""
    ev.add_argument("--payloads", type=float, nargs="+", default=[0.0, 35.0], help="mjx: payload masses, kg (0-35)")
    ev.add_argument("--frictions", type=float, nargs="+", default=[0.4, 0.8], help="mjx: floor friction values")
    ev.add_argument("--task", default="any", help="mjx: send, summon, accompany or any (default)")
    ev.add_argument("--workers", type=int, default=3, help="mjx: workers per site (1-4)")
    ev.add_argument("--pool-size", type=int, default=16, help="mjx: layouts the cases cycle over")
    ev.add_argument(
        "--policy-run",
        default=None,
        help="mjx: drive a trained run's DWA + SARL planner (latest checkpoint) instead of DWA alone",
    )


def _add_lab_arguments(ev) -> None:
    """Options of ``jaxnav eval lab`` and ``jaxnav eval crowdnav-table`` (eval/lab.py, eval/report.py)."""
    ev.add_argument(
        "--methods",
        nargs="+",
        default=["dwa", "vanilla", "contextual", "orca", "social_force", "ppo"],
        help="lab: methods (dwa vanilla contextual orca social_force ppo); a run method without its "
        "run directory is left out with a note",
    )
    for name, trained in (
        ("vanilla", "the generically trained SARL"),
        ("contextual", "the contextually fine-tuned SARL"),
        ("ppo", "the Brax PPO baseline (python -m training.ppo)"),
    ):
        ev.add_argument(
            f"--{name}",
            nargs="+",
            default=None,
            metavar="RUN_DIR",
            help=f"lab: run directory of {trained}; several: independently trained seeds, each its own method "
            f"{name}_seed<k> (k: the run's config seed), with Tables I and II over seeds too"
            + ("; default: the shipped policy export/policies/vanilla_seed0" if name == "vanilla" else ""),
        )
    ev.add_argument(
        "--sweep",
        default=None,
        metavar="SWEEP_DIR",
        help="lab: a finished `jaxnav sweep` of seeds (or of variants): its generic models as vanilla, its runs' "
        "final models as contextual (the variant named contextual) and every other variant as its own method, "
        "each over its seeds",
    )
    ev.add_argument(
        "--lookahead",
        default=None,
        choices=("privileged", "constant_velocity"),
        help="lab: SARL lookahead (default: each run's config)",
    )
    ev.add_argument("--seeds", type=int, default=100, help="lab: test seeds per case (default 100)")
    ev.add_argument("--cases", nargs="+", default=None, help="lab: case names (default: all 20)")
    ev.add_argument(
        "--case-set",
        default="lab",
        choices=("lab", "validation", "holdout"),
        help="lab: the layouts and episodes the cases are drawn on: lab (the test set: report, never tune), "
        "validation (tune here), holdout (the fixed second reporting set); default lab",
    )
    ev.add_argument("--chunk", type=int, default=None, help="lab: episodes per batch (default: all at once)")
    ev.add_argument(
        "--compile-workers",
        type=int,
        default=None,
        help="lab: methods compiled at a time (default: 1 on the CPU, one per method on an accelerator)",
    )
    ev.add_argument("--steps", type=int, default=None, help="lab: horizon in steps (default: the time limit)")
    ev.add_argument(
        "--site",
        nargs="+",
        default=None,
        metavar="KEY=VALUE",
        help="lab: site parameters for every case (before the cases' own), e.g. accompany_goal_lead=0",
    )
    ev.add_argument("--no-orca", action="store_true", help="crowdnav-table: leave the ORCA robot out")
    ev.add_argument(
        "--report",
        default=None,
        help="lab / crowdnav-table: write the report (tables, charts, "
        "trajectories, GIFs, results.json) into this folder",
    )
    ev.add_argument(
        "--failures",
        default=None,
        metavar="DIR",
        help="lab: keep the episode logs and write the failure breakdown into DIR: every failed episode's cause "
        "(clutter or worker contact, moving or standing; target lost; out of the follow band; deadlock; other "
        "timeout) per method, case and scenario in failures.md / failures.json, with example trajectories and GIFs",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxnav",
        description="Train, evaluate and export the navigation policy of a construction-site companion rover "
        "(JAX-vectorised CrowdNav-exact simulator, ORCA checked against RVO2).",
        epilog="Compiled programs are kept in ~/.cache/jaxnav/xla, so a repeated command starts faster; "
        "JAXNAV_COMPILE_CACHE=DIR moves the cache, JAXNAV_COMPILE_CACHE=off disables it. Bad input (a config, "
        "an override, a file that is not valid YAML, a missing run) is reported without a traceback, exit status 2.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    quick = sub.add_parser(
        "quickstart", help="the embedded default job: short SARL train -> evaluate -> export (minutes on a CPU)"
    )
    quick.add_argument("--out", default="runs/quickstart", help="folder for the JSON results")
    quick.set_defaults(func=cmd_quickstart)

    tr = sub.add_parser("train", help="train a value network (IL from ORCA, then deep V-learning)")
    tr.add_argument(
        "config", nargs="?", default=TRAIN_PRESET, help=f"preset name or YAML path (default {TRAIN_PRESET})"
    )
    tr.add_argument("overrides", nargs="*", help="OmegaConf overrides, e.g. rl.episodes=2000 seed=1")
    tr.add_argument("--out", default=None, help="run directory (default runs/<config>)")
    tr.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out from its latest checkpoint, with its saved config (no overrides)",
    )
    tr.add_argument("--quiet", action="store_true", help="no progress bars")
    tr.set_defaults(func=cmd_train)

    _add_curriculum_commands(sub)

    ev = sub.add_parser(
        "eval",
        help="evaluate a trained run (RUN_DIR) or a scripted robot policy on CrowdNav test episodes; "
        "`eval lab` runs the lab benchmark, `eval crowdnav-table RUN_DIR...` the CrowdNav table, "
        "`eval mjx` the kinematic-vs-MJX sim-to-sim table",
        description="jaxnav eval RUN_DIR [overrides]  evaluates a run's latest checkpoint (overrides apply to its "
        "config, e.g. planner.lookahead=constant_velocity); jaxnav eval [overrides] --policy orca evaluates a "
        "scripted robot.",
    )
    ev.add_argument(
        "target",
        nargs="?",
        default=None,
        help="a run directory from `jaxnav train`, a mode (lab, crowdnav-table, mjx), or the first override",
    )
    ev.add_argument("overrides", nargs="*", help="OmegaConf overrides, e.g. env.params.num_humans=3")
    ev.add_argument("--config", default="crowdnav_circle_crossing", help="preset name or YAML path")
    ev.add_argument("--policy", default="orca", choices=("orca", "linear", "random"))
    ev.add_argument("--episodes", type=int, default=None, help="test episodes (default: the config's)")
    ev.add_argument("--seed", type=int, default=None, help="test seed (default: the config's)")
    ev.add_argument("--out", default=None, help="write the result (with provenance) as JSON here")
    _add_lab_arguments(ev)
    _add_mjx_arguments(ev)
    ev.set_defaults(func=cmd_eval)

    bench = sub.add_parser("bench", help="throughput benchmarks")
    bench_sub = bench.add_subparsers(dest="bench", required=True)
    env = bench_sub.add_parser("env", help="environment steps/s against batch size")
    env.add_argument(
        "--batch-sizes", type=int, nargs="+", default=[1, 16, 256, 1024, 4096, 16384], help="batch sizes to time"
    )
    env.add_argument("--steps", type=int, default=100, help="steps per timed rollout")
    env.add_argument("--repeats", type=int, default=3, help="timed repeats (best is kept)")
    env.add_argument("--humans", type=int, default=5, help="CrowdNav: ORCA crowd members per env (CrowdNav's humans)")
    env.add_argument("--out", default=None, help="write rows and provenance as JSON here")
    env.add_argument(
        "--scenario",
        default="crowdnav",
        choices=("crowdnav", "site"),
        help="crowdnav (default) or the construction site (envs/site.py)",
    )
    env.add_argument("--workers", type=int, default=4, help="site: workers per env (1-4)")
    env.add_argument("--pool-size", type=int, default=8, help="site: pre-generated layouts to reset from")
    env.add_argument("--no-sensing", action="store_true", help="site: observe the truth (no sensor model)")
    env.add_argument(
        "--crowd-model",
        default="orca",
        choices=("orca", "social_force"),
        help="site: how workers avoid clutter and each other (default orca; social_force is "
        "cheaper per step, see benchmarks/RESULTS.md)",
    )
    env.add_argument(
        "--worker-obstacle-slots",
        type=_obstacle_slots,
        default=(4, 8, 4),
        metavar="S,B,C|all",
        help="site: the nearest segments, boxes and circles each env's workers avoid (default 4,8,4; "
        "all: every edge of the layout)",
    )
    env.add_argument(
        "--reset-select-bytes",
        type=int,
        default=0,
        help="site: reset the first chunk of finished envs by gather + select on state leaves of at "
        "most this many bytes per env, by scatter on larger ones (0: scatter all; envs/wrappers.py)",
    )
    env.set_defaults(func=cmd_bench_env)
    pol = bench_sub.add_parser("policy", help="planner decisions/s against batch size")
    pol.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 64, 1024], help="batch sizes to time")
    pol.add_argument(
        "--variants",
        nargs="+",
        default=["holonomic81_privileged", "husky_lattice_constvel"],
        choices=("holonomic81_privileged", "holonomic81_constvel", "husky_lattice_constvel"),
    )
    pol.add_argument("--dtypes", nargs="+", default=["float32"], choices=("float32", "bfloat16"))
    pol.add_argument(
        "--value-backends",
        nargs="+",
        default=["xla"],
        choices=_value_backend_names(),
        help="how the value network runs (jaxnav.value_backends): xla (the Flax module) or wgmma "
        "(Pallas Mosaic GPU kernels for Hopper; bf16, meant for GPUs, interpreted and slow elsewhere)",
    )
    pol.add_argument("--inner", type=int, default=10, help="chained decisions per timed call")
    pol.add_argument("--repeats", type=int, default=3, help="timed repeats (best is kept)")
    pol.add_argument("--out", default=None, help="write rows and provenance as JSON here")
    pol.set_defaults(func=cmd_bench_policy)
    _add_site_commands(sub)
    _add_export_commands(sub, bench_sub)
    _add_ros2_command(sub)
    return parser


def _add_site_commands(sub) -> None:
    """``jaxnav map import`` and ``jaxnav render layout``."""
    map_parser = sub.add_parser("map", help="real site maps")
    map_sub = map_parser.add_subparsers(dest="map", required=True)
    imp = map_sub.add_parser(
        "import",
        help="ROS map (YAML + PGM/PNG) or point cloud (PCD/PLY) -> ROS YAML + PGM",
        description="Import a ROS map_server map or a point cloud and write it as a map_server YAML + trinary "
        "PGM pair (unknown space stays unknown; the planner treats it as an obstacle). Existing files are not "
        "overwritten without --force.",
    )
    imp.add_argument("src", help="a ROS map .yaml, or a point cloud .pcd / .ply / .npy / .xyz")
    imp.add_argument(
        "--out",
        required=True,
        metavar="DIR|FILE.yaml",
        help="folder for NAME.yaml + NAME.pgm, or the .yaml path itself (the PGM goes next to it)",
    )
    imp.add_argument("--name", default=None, help="output name in the --out folder (default: the source's stem)")
    imp.add_argument("--force", action="store_true", help="overwrite existing output files")
    imp.add_argument("--resolution", type=float, default=None, help="point clouds: cell size in m (default 0.05)")
    imp.add_argument("--floor-z", type=float, default=None, help="point clouds: floor height (default: estimated)")
    imp.add_argument(
        "--min-height", type=float, default=None, help="point clouds: lowest obstacle above the floor (default 0.08 m)"
    )
    imp.add_argument(
        "--max-height",
        type=float,
        default=None,
        help="point clouds: robot height; higher points are overhead and dropped (default 1.2 m)",
    )
    imp.add_argument("--min-points", type=int, default=None, help="point clouds: returns needed to occupy a cell")
    imp.add_argument("--preview", action="store_true", help="also write a picture, NAME.png")
    imp.set_defaults(func=cmd_map_import)

    render_parser = sub.add_parser("render", help="top-down pictures")
    render_sub = render_parser.add_subparsers(dest="render", required=True)
    lay = render_sub.add_parser("layout", help="render generated construction-site layouts to a PNG")
    lay.add_argument(
        "overrides",
        nargs="*",
        help="layout params, e.g. num_tall=30 passage_width=1.2 "
        "area_size=[30,20]; config.NAME=VALUE for static config, e.g. config.grid_resolution=0.25",
    )
    lay.add_argument("--seed", type=int, default=0, help="layout seed")
    lay.add_argument("--out", required=True, help="PNG file to write")
    lay.add_argument("--gallery", type=int, default=None, metavar="N", help="render N layouts into one PNG")
    lay.add_argument("--ncols", type=int, default=None, help="gallery columns (default: up to 4)")
    lay.add_argument("--raw", action="store_true", help="skip the redraw / repair step (may show infeasible layouts)")
    lay.set_defaults(func=cmd_render_layout)
    epi = render_sub.add_parser("episode", help="roll a short site episode (DWA-only planner) and save a GIF")
    epi.add_argument("--out", required=True, help="GIF file to write")
    epi.add_argument("--seed", type=int, default=0, help="layout and episode seed")
    epi.add_argument("--task", default="send", choices=("send", "summon", "accompany"))
    epi.add_argument("--steps", type=int, default=80, help="maximum steps (0.25 s each)")
    epi.add_argument("--workers", type=int, default=3, choices=(1, 2, 3, 4))
    epi.add_argument("--stride", type=int, default=1, help="every STRIDE-th step becomes a frame")
    epi.set_defaults(func=cmd_render_episode)


def cmd_export(args) -> int:
    """Export a run's checkpoint to a versioned artifact (weights.safetensors + manifest.json)."""
    from export.artifact import export_run

    with _no_empty_directory_left(args.out):
        manifest = export_run(args.run_dir, args.out, step=args.step, onnx=args.onnx, worker_check=args.worker_check)
    net, cand = manifest["network"], manifest["candidates"]
    check = manifest["worker_check"]
    print(
        f"wrote {args.out}: {net['name']} ({net['param_count']:,} params), {cand['num_candidates']} "
        f"{cand['set']} candidates ({cand['kinematics']}), lookahead constant_velocity (trained with "
        f"{manifest['lookahead']['trained_with']}), checkpoint {manifest['training']['checkpoint_step']}, "
        f"worker check {'on' if check['enabled'] else 'OFF'}, "
        f"sha256 {manifest['weights']['sha256'][:12]}..."
    )
    if manifest.get("onnx"):
        onnx = manifest["onnx"]
        print(
            f"  + {onnx['file']} (opset {onnx['opset']}, workers axis {onnx['workers_axis']}): onnxruntime matches "
            f"JAX to {onnx['check']['max_rel_error']:.1e} relative; sha256 {onnx['sha256'][:12]}..."
        )
    return 0


def _onnx_bench_note(args) -> str | None:
    """Why ``bench runtime`` has no onnxruntime rows (``None``: it has them)."""
    import importlib.util

    from export.onnx_export import INSTALL_HINT, missing_packages

    if "onnxruntime" not in args.backends:
        return None
    if importlib.util.find_spec("onnxruntime") is None:
        return f"onnxruntime rows skipped: onnxruntime is not installed ({INSTALL_HINT})"
    if args.artifact:
        manifest = json.loads((Path(args.artifact) / "manifest.json").read_text())
        return None if manifest.get("onnx") else "onnxruntime rows skipped: the artifact has no ONNX model (--onnx)"
    missing = missing_packages()
    return (
        f"onnxruntime rows skipped: {', '.join(missing)} not installed to export the ONNX models ({INSTALL_HINT})"
        if missing
        else None
    )


def cmd_bench_runtime(args) -> int:
    """p50 / p99 per decision of the runtime on one CPU core (a subprocess with 1 BLAS / onnxruntime thread, pinned)."""
    import os
    import subprocess
    import tempfile

    from rich.console import Console
    from rich.table import Table

    from jaxnav.provenance import provenance

    if args.decisions <= 0 or args.workers < 0 or args.clutter < 0:
        raise ValueError("--decisions must be positive, --workers and --clutter >= 0")
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).resolve().parents[1]), env.get("PYTHONPATH", "")])
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    note = _onnx_bench_note(args)
    backends = [b for b in args.backends if b == "numpy" or note is None]
    if note:
        print(f"  note: {note}", flush=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        targets = [(None, args.artifact)] if args.artifact else []
        if not targets:
            from export.artifact import random_artifact

            targets = [
                (
                    name,
                    random_artifact(
                        Path(tmp) / name, name, max_workers=max(5, args.workers), onnx="onnxruntime" in backends
                    ),
                )
                for name in args.candidates
            ]
        for name, artifact in targets:
            for backend in backends:
                cmd = (
                    [
                        sys.executable,
                        "-m",
                        "export.bench",
                        str(artifact),
                        "--decisions",
                        str(args.decisions),
                        "--workers",
                        str(args.workers),
                        "--clutter",
                        str(args.clutter),
                        "--backend",
                        backend,
                    ]
                    + (["--pin-core", str(cores[-1])] if cores else [])
                    + (["--score-all"] if args.score_all else [])
                )
                proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
                if proc.returncode != 0:
                    raise ValueError(f"runtime benchmark failed: {proc.stderr.strip()[-2000:]}")
                rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
                print(
                    f"  {name or artifact} ({backend}): p50 {rows[-1]['p50_ms']:.3f} ms, "
                    f"p99 {rows[-1]['p99_ms']:.3f} ms",
                    flush=True,
                )
    valued = "every candidate valued" if args.score_all else "admissible candidates valued"
    table = Table(
        title=f"runtime, ms per decision on one core ({args.workers} workers, {args.clutter} obstacles, "
        f"{args.decisions} decisions, validation included, {valued})"
    )
    for column in (
        "candidates",
        "K",
        "network",
        "backend",
        "mean admissible",
        "p50",
        "mean",
        "p90",
        "p99",
        "max",
        "scene p99",
        "p99 <= 1 ms",
    ):
        table.add_column(column, justify="right")
    for row in rows:
        scene = row.get("scene_median_p99_ms")
        table.add_row(
            f"{row['candidate_set']} ({row['kinematics']})",
            str(row["candidates"]),
            row["network"],
            row["backend"],
            f"{row['admissible_mean']:.1f}",
            f"{row['p50_ms']:.3f}",
            f"{row['mean_ms']:.3f}",
            f"{row['p90_ms']:.3f}",
            f"{row['p99_ms']:.3f}",
            f"{row['max_ms']:.3f}",
            "-" if scene is None else f"{scene:.3f}",
            "yes" if row["p99_ms"] <= 1.0 else "no",
        )
    console = Console()
    (console if console.is_terminal else Console(width=132)).print(table)  # a log or pipe: not cut to 80 columns
    print(
        "scene p99: the 99th percentile over the 256 scenes of each scene's median time (host jitter removed; "
        "needs --decisions >= 768)"
    )
    if note:
        print(f"note: {note}")
    _write_json(args.out, {"benchmark": "runtime", "rows": rows, "onnx_note": note, "provenance": provenance()})
    return 0


def _add_export_commands(sub, bench_sub) -> None:
    """``jaxnav export`` and ``jaxnav bench runtime``."""
    exp = sub.add_parser("export", help="export a trained run to a rover artifact (safetensors + manifest.json)")
    exp.add_argument("run_dir", help="a run directory from `jaxnav train`")
    exp.add_argument("--out", required=True, help="artifact directory to write")
    exp.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
    exp.add_argument(
        "--onnx",
        action="store_true",
        help="also write value_net.onnx, checked against JAX (pip install 'jaxnav[onnx]')",
    )
    exp.add_argument(
        "--no-worker-check",
        dest="worker_check",
        action="store_false",
        help="export with the DWA worker check off where the run had none (default: on, 1 s / 0.2 m; the manifest "
        "says which)",
    )
    exp.set_defaults(func=cmd_export)
    rt = bench_sub.add_parser("runtime", help="runtime latency per decision on one CPU core (numpy, onnxruntime)")
    rt.add_argument(
        "--candidates",
        nargs="+",
        default=["holonomic81", "husky_lattice"],
        choices=("holonomic81", "husky_lattice"),
        help="candidate sets (random-init SARL artifacts)",
    )
    rt.add_argument("--artifact", default=None, help="time this artifact instead")
    rt.add_argument("--decisions", type=int, default=2000, help="timed decisions per candidate set")
    rt.add_argument("--workers", type=int, default=5, help="workers per scene")
    rt.add_argument(
        "--clutter",
        type=int,
        default=6,
        help="clutter primitives per scene within 5 m (a third each segments, boxes, circles)",
    )
    rt.add_argument(
        "--backends",
        nargs="+",
        default=["numpy", "onnxruntime"],
        choices=("numpy", "onnxruntime"),
        help="value-network backends (onnxruntime rows are skipped, with a note, when unavailable)",
    )
    rt.add_argument(
        "--score-all",
        action="store_true",
        help="value every candidate, as the JAX planner does (default: the admissible ones and the brake)",
    )
    rt.add_argument("--out", default=None, help="write rows and provenance as JSON here")
    rt.set_defaults(func=cmd_bench_runtime)


def cmd_ros2_node(args) -> int:
    """``jaxnav ros2-node ARTIFACT [ROS_ARGS...]``: the rover's ROS 2 node (export/ros2_node.py; needs a sourced ROS 2)."""
    from export.ros2_node import main as ros2_main

    return ros2_main([args.artifact, *args.ros_args])


def _add_ros2_command(sub) -> None:
    ros = sub.add_parser(
        "ros2-node",
        help="run the rover's ROS 2 navigation node on an artifact (source ROS 2 first)",
        description="Subscribes odometry, people (PoseArray), LaserScan and the keypad; publishes "
        "cmd_vel at >= 10 Hz; logic in export/node_core.py. ROS arguments follow, e.g. --ros-args "
        "-p bench:=[8.0,0.0,0.0] -p zones:=[0.0,0.0,3.14].",
    )
    ros.add_argument("artifact", help="artifact directory (from `jaxnav export`)")
    ros.add_argument("ros_args", nargs=argparse.REMAINDER, help="--ros-args ... passed to rclpy")
    ros.set_defaults(func=cmd_ros2_node)


def cmd_curriculum(args) -> int:
    """``jaxnav curriculum CONFIG``: train the stages of a curriculum in order."""
    from rich.console import Console
    from rich.table import Table

    from training.curriculum import run_curriculum

    out, config = _config_or_resume(args, CURRICULUM_PRESET, "curriculum")
    with _no_empty_directory_left(out):
        summary = run_curriculum(config, out, resume=args.resume, progress=not args.quiet)
    table = Table(title=f"{summary['name']}: per-stage test episodes and policy shift")
    for column in (
        "stage",
        "scenario",
        "success",
        "collision",
        "clutter coll.",
        "timeout",
        "time (s)",
        "KL to previous",
        "agreement",
    ):
        table.add_column(column, justify="right")
    for stage in summary["stages"]:
        test, shift = stage.get("test", {}), stage.get("shift", {})
        cell = lambda d, k, f="{:.3f}": f.format(d[k]) if k in d else "-"  # noqa: E731
        table.add_row(
            f"{stage['stage']} {stage['name']}",
            stage["scenario"],
            cell(test, "success_rate"),
            cell(test, "collision_rate"),
            cell(test, "clutter_collision_rate"),
            cell(test, "timeout_rate"),
            cell(test, "nav_time", "{:.2f}"),
            cell(shift, "shift_kl", "{:.4f}"),
            cell(shift, "agreement"),
        )
    Console().print(table)
    print(
        f"curriculum done in {summary['wall_seconds']:.0f} s; stages under {out} (each a run directory), "
        "summary in curriculum.json"
    )
    return 0


def cmd_sweep(args) -> int:
    """``jaxnav sweep CONFIG``: a batch of curriculum runs in one vmapped, sharded program per stage."""
    import configs
    from eval import seeds
    from training.sweep import run_sweep

    if args.distributed or args.coordinator is not None or args.num_processes is not None:
        from training.distributed import initialize

        process, processes = initialize(args.coordinator, args.num_processes, args.process_id)
        print(f"process {process} of {processes}: runs split over {processes} processes", flush=True)
    out = args.out or str(Path("runs") / Path(args.config).stem)
    _check_overrides(args.overrides)
    if args.resume:
        if args.overrides:
            raise ValueError("--resume continues the sweep in --out with its saved sweep.yaml; it takes no overrides")
        config = None
    else:
        config = configs.load(args.config, args.overrides)
    with _no_empty_directory_left(out):
        summary = run_sweep(config, out, progress=not args.quiet, one_by_one=args.one_by_one, resume=args.resume)
    if summary["process"] != 0:
        print(f"process done: {summary['runs']} runs in {summary['wall_seconds']:.0f} s; process 0 writes {out}")
        return 0
    groups = seeds.sweep_groups(summary["results"])
    if any(len({r["seed"] for r in runs}) > 1 for runs in groups.values()):  # several seeds: intervals over them
        over = seeds.sweep_markdown(seeds.sweep_over_seeds(summary["results"]))
        (Path(out) / "seeds.md").write_text(over)
        print(over)
    print(
        f"{summary['runs']} runs on {summary['devices']} device(s) in {summary['wall_seconds']:.0f} s "
        f"(stages: {', '.join(f'{s:.0f} s' for s in summary['stage_seconds'])}); best run {summary['best_run']} "
        f"by {summary['selected_on']} {summary['select']}, saved as {out}/best (every run's model under {out}/runs); "
        "tables results.md/.csv/.json"
        + (", seeds.md" if (Path(out) / "seeds.md").is_file() else "")
        + ", plot sweep.png"
    )
    return 0


def _add_curriculum_commands(sub) -> None:
    cur = sub.add_parser(
        "curriculum",
        help="train a contextual curriculum: generic pretraining, then site stages with the policy-shift (KL) penalty",
    )
    cur.add_argument(
        "config",
        nargs="?",
        default=CURRICULUM_PRESET,
        help="preset name or YAML path (default curriculum_quick; curriculum_site on a GPU)",
    )
    cur.add_argument("overrides", nargs="*", help="OmegaConf overrides, e.g. base.kl.weight=0 seed=1")
    cur.add_argument("--out", default=None, help="output directory (default runs/<config>)")
    cur.add_argument(
        "--resume", action="store_true", help="continue the curriculum in --out, with its saved config (no overrides)"
    )
    cur.add_argument("--quiet", action="store_true", help="no progress bars")
    cur.set_defaults(func=cmd_curriculum)

    sw = sub.add_parser(
        "sweep",
        help="train a grid or random sample of curriculum hyperparameters x seeds as one "
        "batch (vmapped, sharded over the local devices)",
    )
    sw.add_argument("config", help="sweep preset name or YAML path (e.g. sweep_site)")
    sw.add_argument("overrides", nargs="*", help="OmegaConf overrides, e.g. seeds=[0,1] pretrained=runs/x/00_generic")
    sw.add_argument("--out", default=None, help="output directory (default runs/<config>)")
    sw.add_argument("--one-by-one", action="store_true", help="train the runs sequentially (the unbatched reference)")
    sw.add_argument(
        "--resume",
        action="store_true",
        help="continue the sweep in --out from its last finished stage, with its saved sweep.yaml (no overrides)",
    )
    sw.add_argument("--quiet", action="store_true", help="no progress bars")
    dist = sw.add_argument_group(
        "several hosts",
        "run the same command on every host; each trains a slice of the "
        "runs, process 0 writes the results (README: Several devices)",
    )
    dist.add_argument(
        "--distributed",
        action="store_true",
        help="jax.distributed.initialize() with the cluster detected (SLURM, Open MPI, Kubernetes)",
    )
    dist.add_argument("--coordinator", default=None, metavar="HOST:PORT", help="process 0's address (plain hosts)")
    dist.add_argument("--num-processes", type=int, default=None, help="number of processes (plain hosts)")
    dist.add_argument("--process-id", type=int, default=None, help="this process's index (plain hosts)")
    sw.set_defaults(func=cmd_sweep)


def enable_compilation_cache(path: str | None = None) -> str | None:
    """Keep compiled XLA programs on disk (JAX's persistent compilation cache), so a second run of the same
    command skips most compilation (a site step's compilation dominates a short run).

    ``path``, else ``$JAXNAV_COMPILE_CACHE``, else ``~/.cache/jaxnav/xla``; ``off`` disables it. Programs
    that compile in under a second are not stored. Returns the directory used (``None`` when off).
    """
    import os

    import jax

    path = path or os.environ.get("JAXNAV_COMPILE_CACHE") or str(Path.home() / ".cache" / "jaxnav" / "xla")
    if path.lower() in ("off", "0", "none", ""):
        return None
    if jax.config.jax_compilation_cache_dir:  # the user (or a test harness) chose one already
        return jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    enable_compilation_cache()
    from jaxnav.provenance import git_commit

    git_commit()  # the commit this process started from (results written later record it)
    try:
        return args.func(args)
    except ValueError as error:
        print(f"jaxnav: error: {error}", file=sys.stderr)
        return 2
    except Exception as error:
        line = _yaml_error_line(error)  # a config or run file that is not valid YAML: a usage error too
        if line is None:
            raise
        print(f"jaxnav: error: {line}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
