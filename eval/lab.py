"""The paper's lab benchmark in simulation: two scenarios x ten scripted cases, every method, with CIs.

The paper (Sec. V, lab evaluation) ran "two scenarios with 10 distinct test cases each": scenario 1
navigates between the central workbench and the work zones around workers amid obstacles (*send*
and *summon*); scenario 2 accompanies a worker in constrained space between zones (*accompany*).
Each case here is a small declarative :class:`LabCase` (layout parameter overrides and a layout
seed, worker behaviour weights and count, site overrides, the task); its layout is generated once
(the lab's fixed physical set-up) and the case is repeated over ``seeds`` episodes whose keys come
from the **test** stream (:func:`jaxnav.seeding.episode_keys`; case ``c`` uses episode indices
``c * CASE_STRIDE + i``), so lab seeds never meet training seeds. Every method plays the same keys
on the same layouts (common random numbers: differences between methods are paired). In scenario 2
the workers walk at 0.6 m/s (carrying tools between zones): at the default 1 m/s, the Husky's top
speed, no method can stay in the accompany band once the target leaves.

:func:`run_lab` rolls each method as **one** jitted program vmapped over ``cases x seeds`` (optionally
in equal chunks, one compilation), scores the shared :class:`~eval.steplog.StepLog` with
:func:`eval.metrics.episode_metrics` and summarises per case, per scenario and overall with
:func:`eval.metrics.summarize` (Wilson / bootstrap CIs). :func:`table_rows` gives Table I
(comfortable delivery, comfortable encounter) and Table II (success, collision, freeze, time) in the
paper's format, with the paper's published numbers alongside (:data:`PAPER`) for reference only:
the simulated lab is not the authors' physical sandbox.

Methods: ``dwa`` (DWA only), ``vanilla`` and ``contextual`` (DWA + SARL from a training run
directory each; a method without a run directory or checkpoint is left out with a note, never
faked; several directories of one method are independently trained seeds, one method each,
summarised over seeds by :mod:`eval.seeds`), ``orca`` and ``social_force`` robots. A SARL
method's lookahead scores candidates with the reward its run was trained with
(:func:`eval.site_rollout.reward_model`: a contextual stage's raised penalties or danger term belong
to its policy), not the lab's; the env's reward is used for nothing else here (the metrics come
from the logs). :func:`run_crowdnav` scores runs on CrowdNav circle crossing with the same metrics
code.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs import site
from envs import site_layout as sl
from envs import site_workers as sw
from envs.dwa import DWA_DEFAULTS
from eval import site_rollout as sr
from eval.steplog import StepLog
from jaxnav.seeding import PHASES, episode_keys, phase_stream

CASE_STRIDE = 1_000_000
"""Test-stream episode indices reserved per case: case ``c`` seed ``i`` is episode ``c * CASE_STRIDE + i``."""
_LAYOUT_SLOT = 2**32 - 1  # the test-stream index of a case's layout key (never an episode index)
SCENARIOS = {1: "scenario 1: workbench <-> work zones (send, summon)", 2: "scenario 2: accompany between zones"}
LAB_METHODS = ("dwa", "vanilla", "contextual", "orca", "social_force", "ppo")
RUN_METHODS = ("vanilla", "contextual", "ppo")
METHOD_LABELS = {
    "dwa": "DWA",
    "vanilla": "DWA+SARL (Vanilla)",
    "contextual": "DWA+SARL (Contextual)",
    "orca": "ORCA robot",
    "social_force": "Social-force robot",
    "sarl": "DWA+SARL",
    "ppo": "PPO",
}

TABLE_I = (("comfortable_delivery", "Comf. Delivery"), ("comfortable_encounter_rate", "Comf. Encounter"))
TABLE_II = (("success", "Success"), ("collision", "Collision"), ("frozen", "Freeze"), ("nav_time", "Time (s)"))
CROWDNAV_TABLE = (
    ("success", "Success"),
    ("collision", "Collision"),
    ("nav_time", "Time (s)"),
    ("danger_frequency", "Disc. freq."),
    ("min_gap_in_danger", "Avg. min sep. in danger (m)"),
)
"""CrowdNav's test columns; the last two with CrowdNav's conventions (:func:`eval.metrics.crowdnav_table`:
pooled over episodes, no interval)."""
TABLES = {"I": TABLE_I, "II": TABLE_II, "crowdnav": CROWDNAV_TABLE}

PAPER = {
    "dwa": {
        "comfortable_delivery": 0.82,
        "comfortable_encounter_rate": 0.56,
        "success": 0.83,
        "collision": 0.05,
        "frozen": 0.95,
        "nav_time": 29.40,
    },
    "vanilla": {
        "comfortable_delivery": 0.95,
        "comfortable_encounter_rate": 0.87,
        "success": 1.00,
        "collision": 0.07,
        "frozen": 0.23,
        "nav_time": 25.59,
    },
    "contextual": {
        "comfortable_delivery": 0.97,
        "comfortable_encounter_rate": 0.91,
        "success": 1.00,
        "collision": 0.05,
        "frozen": 0.10,
        "nav_time": 25.89,
    },
}
"""The paper's Tables I and II (physical lab, 10 cases x 6 runs shared by three methods), for reference."""


# ------------------------------------------------------------------------------------------------
# cases


@dataclasses.dataclass(frozen=True)
class LabCase:
    """One scripted test case.

    ``layout``: :class:`~envs.site_layout.SiteLayoutParams` overrides; ``behaviors``: behaviour
    name -> weight (others 0; :data:`envs.site_workers.BEHAVIORS`); ``workers``: other
    :class:`~envs.site_workers.WorkerBehaviorParams` overrides; ``site``: other
    :class:`~envs.site.SiteParams` overrides. In accompany cases the env makes worker 0 the zone-walking
    target; the weights draw the others.
    """

    name: str
    scenario: int
    task: str
    description: str
    layout_seed: int
    num_workers: int
    behaviors: dict
    layout: dict = dataclasses.field(default_factory=dict)
    workers: dict = dataclasses.field(default_factory=dict)
    site: dict = dataclasses.field(default_factory=dict)

    def spec(self) -> dict:
        """The declarative spec as plain data (for reports)."""
        return {k: v for k, v in dataclasses.asdict(self).items()}

    def behavior_weights(self) -> np.ndarray:
        unknown = sorted(set(self.behaviors) - set(sw.BEHAVIORS))
        if unknown:
            raise ValueError(f"case {self.name}: unknown behaviour(s) {unknown}; known: {sw.BEHAVIORS}")
        return np.array([float(self.behaviors.get(b, 0.0)) for b in sw.BEHAVIORS], np.float32)


_MIXED = {"stop_and_go": 1, "pacing": 1, "tool_retrieval": 1, "lifting": 1, "zone_walk": 1}
_STANDING = dict(stop_duration_min=30.0, stop_duration_max=60.0, stop_spread=0.3)  # stands for the whole episode
_CARRY = dict(walk_speed=0.6)  # scenario 2: workers migrate carrying tools; the 1 m/s Husky can keep up
_COMPACT = dict(
    area_size=[28.0, 20.0],
    bench_distance_min=9.0,
    bench_distance_max=11.0,
    num_zones=4,
    zone_spacing=4.0,
    num_tall=14,
    num_low=14,
)

SCENARIO_1 = (
    LabCase(
        "s1_wall_installers_send",
        1,
        "send",
        "send: two workers install hardware at the formwork wall (stop-and-go) around the start zone",
        101,
        2,
        {"stop_and_go": 1},
    ),
    LabCase(
        "s1_standing_summon",
        1,
        "summon",
        "summon: three workers stand still at their zones (measuring, sawing); the caller's zone is among them",
        102,
        3,
        {"stop_and_go": 1},
        workers=_STANDING,
    ),
    LabCase(
        "s1_pacing_send",
        1,
        "send",
        "send: two workers pace in place (3 m bands) near the zones",
        103,
        2,
        {"pacing": 1},
        workers=dict(pacing_half_width=1.5),
    ),
    LabCase(
        "s1_tool_retrieval_summon",
        1,
        "summon",
        "summon: three workers fetch tools back and forth 1.5-3 m from their work points",
        104,
        3,
        {"tool_retrieval": 1},
        workers=dict(close_range_min=1.5),
    ),
    LabCase(
        "s1_panel_lifting_send",
        1,
        "send",
        "send: two workers lift and carry panels (safety radius swells to 0.9 m)",
        105,
        2,
        {"lifting": 1},
        workers=dict(lift_radius=0.9),
    ),
    LabCase(
        "s1_zone_walkers_summon",
        1,
        "summon",
        "summon: three workers move between zones along the wall (short dwells)",
        106,
        3,
        {"zone_walk": 1},
        workers=dict(zone_dwell_min=2.0, zone_dwell_max=6.0),
    ),
    LabCase(
        "s1_dense_clutter_send",
        1,
        "send",
        "send: dense clutter (32 tall, 34 low objects), three mixed workers",
        107,
        3,
        _MIXED,
        layout=dict(num_tall=32, num_low=34),
    ),
    LabCase(
        "s1_narrow_passages_summon",
        1,
        "summon",
        "summon: 1.3 m passages (robot 1.2 m wide) among 30 tall objects, three mixed workers",
        108,
        3,
        _MIXED,
        layout=dict(passage_width=1.3, num_tall=30),
    ),
    LabCase(
        "s1_compact_site_send",
        1,
        "send",
        "send: compact 28 x 20 m site, bench 9-11 m from the zones, four mixed workers",
        109,
        4,
        _MIXED,
        layout=_COMPACT,
    ),
    LabCase(
        "s1_crowded_wall_summon",
        1,
        "summon",
        "summon: four engrossed workers (none attends the robot) crowd three zones 3.5 m apart",
        110,
        4,
        _MIXED,
        layout=dict(num_zones=3, zone_spacing=3.5),
        workers=dict(attention_prob=0.0),
    ),
)

SCENARIO_2 = (
    LabCase(
        "s2_solo_target",
        2,
        "accompany",
        "accompany: the target alone walks to the next zone",
        201,
        1,
        {"zone_walk": 1},
        workers=_CARRY,
    ),
    LabCase(
        "s2_installer_nearby",
        2,
        "accompany",
        "accompany: a stop-and-go installer works near the target's path",
        202,
        2,
        {"stop_and_go": 1},
        workers=_CARRY,
    ),
    LabCase(
        "s2_pacing_nearby",
        2,
        "accompany",
        "accompany: two workers pace in place along the wall",
        203,
        3,
        {"pacing": 1},
        workers=_CARRY,
    ),
    LabCase(
        "s2_tool_retrieval_nearby",
        2,
        "accompany",
        "accompany: two workers fetch tools back and forth near the zones",
        204,
        3,
        {"tool_retrieval": 1},
        workers=_CARRY,
    ),
    LabCase(
        "s2_panel_lifter_nearby",
        2,
        "accompany",
        "accompany: a worker lifts panels (radius swells to 0.9 m) beside the path",
        205,
        2,
        {"lifting": 1},
        workers=dict(_CARRY, lift_radius=0.9),
    ),
    LabCase(
        "s2_two_migrating",
        2,
        "accompany",
        "accompany: a second worker also migrates between zones",
        206,
        2,
        {"zone_walk": 1},
        workers=dict(_CARRY, zone_dwell_min=2.0, zone_dwell_max=6.0),
    ),
    LabCase(
        "s2_constrained_strip",
        2,
        "accompany",
        "accompany: clutter up to 1 m from the work strip, 1.3 m passages, three mixed workers",
        207,
        3,
        _MIXED,
        layout=dict(work_strip_clearance=1.0, access_clearance=1.2, passage_width=1.3, num_tall=32),
        workers=_CARRY,
    ),
    LabCase(
        "s2_low_clutter_floor",
        2,
        "accompany",
        "accompany: floor strewn with low objects (40: cables, tools, sockets), three mixed workers",
        208,
        3,
        _MIXED,
        layout=dict(num_low=40, num_tall=16, low_mix=[2.0, 1.0, 1.0, 2.0, 2.0]),
        workers=_CARRY,
    ),
    LabCase(
        "s2_close_zones",
        2,
        "accompany",
        "accompany: six zones 3 m apart, four mixed workers",
        209,
        4,
        _MIXED,
        layout=dict(num_zones=6, zone_spacing=3.0),
        workers=_CARRY,
    ),
    LabCase(
        "s2_compact_site",
        2,
        "accompany",
        "accompany: compact 28 x 20 m site, two workers standing still",
        210,
        3,
        {"stop_and_go": 1},
        layout=_COMPACT,
        workers=dict(_STANDING, **_CARRY),
    ),
)

LAB_CASES = SCENARIO_1 + SCENARIO_2


def validate_cases(cases) -> None:
    """Raise ``ValueError`` naming the problem: duplicate names or specs, bad scenario/task pairs, counts."""
    cases = tuple(cases)
    if not cases:
        raise ValueError("no lab cases given")
    names = [c.name for c in cases]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ValueError(f"duplicate lab case name(s) {duplicates}")
    specs = {}
    for c in cases:
        if c.scenario not in SCENARIOS:
            raise ValueError(f"case {c.name}: scenario must be one of {sorted(SCENARIOS)}, got {c.scenario}")
        allowed = ("accompany",) if c.scenario == 2 else ("send", "summon")
        if c.task not in allowed:
            raise ValueError(f"case {c.name}: scenario {c.scenario} runs {allowed}, got task {c.task!r}")
        if not 1 <= int(c.num_workers) <= 4:
            raise ValueError(f"case {c.name}: num_workers must be in [1, 4], got {c.num_workers}")
        weights = c.behavior_weights()
        if np.any(weights < 0) or weights.sum() <= 0:
            raise ValueError(f"case {c.name}: behaviour weights must be >= 0 with a positive sum, got {c.behaviors}")
        key = repr({k: v for k, v in c.spec().items() if k not in ("name", "description")})
        if key in specs:
            raise ValueError(f"cases {specs[key]} and {c.name} have the same spec")
        specs[key] = c.name


def make_lab_env(
    max_workers: int = 4,
    layout_config: sl.SiteLayoutConfig = sl.DEFAULT_CONFIG,
    num_clutter_entities: int = 8,
    sensing_on: bool = True,
) -> site.SiteEnv:
    """The simulated lab: Husky, up to four workers, full-size layout grid, two-camera sensing."""
    return site.SiteEnv(
        max_workers=max_workers,
        layout_config=layout_config,
        num_clutter_entities=num_clutter_entities,
        sensing_on=sensing_on,
    )


def case_params(env: site.SiteEnv, case: LabCase, base: dict | None = None) -> site.SiteParams:
    """The case's SiteParams: ``base`` site overrides, then the case's layout / worker / site overrides."""
    base = dict(base or {})
    layout = {**base.pop("layout", {}), **case.layout}
    workers = {
        **base.pop("workers", {}),
        **case.workers,
        "num_workers": int(case.num_workers),
        "behavior_weights": case.behavior_weights(),
    }
    if int(case.num_workers) > env.max_workers:
        raise ValueError(f"case {case.name} needs {case.num_workers} workers; the env holds {env.max_workers}")
    try:
        return env.make_params(**{**base, **case.site}, layout=layout, workers=workers)
    except ValueError as error:
        raise ValueError(f"case {case.name}: {error}") from None


@dataclasses.dataclass(frozen=True)
class CaseSet:
    """Which layouts and episodes the lab's case generators are drawn on.

    The 20 cases are generators (layout parameters, worker behaviours, task); a case set fixes the layout
    each generator is drawn on (the ``layout_phase`` stream of the case's ``layout_seed``, slot
    ``layout_slot``) and the episode keys its seeds play (the ``episode_phase`` stream, case ``c`` seed
    ``i`` = episode ``c * CASE_STRIDE + episode_offset + i``).
    """

    name: str
    description: str
    layout_phase: str
    layout_slot: int
    episode_phase: str
    episode_offset: int = 0

    @property
    def max_seeds(self) -> int:
        return CASE_STRIDE - self.episode_offset


CASE_SETS = {
    "lab": CaseSet("lab", "the lab's test set: report on it, never tune on it", "test", _LAYOUT_SLOT, "test"),
    "validation": CaseSet(
        "validation",
        "the same generators on validation layouts and episodes: tune here",
        "val",
        _LAYOUT_SLOT,
        "val",
    ),
    "holdout": CaseSet(
        "holdout",
        "the same generators on other test layouts and episodes: the fixed second set for reporting",
        "test",
        _LAYOUT_SLOT - 1,
        "test",
        CASE_STRIDE // 2,
    ),
}
"""The case sets (:class:`CaseSet`). ``lab`` is the test set. ``validation`` draws every layout and episode
from the validation streams, which training and the test never use. ``holdout`` draws other layouts from the
test streams and plays the second half of each case's episode range, so its episodes never meet the lab's."""


def get_case_set(name: str | CaseSet) -> CaseSet:
    """The :class:`CaseSet` called ``name`` (:data:`CASE_SETS`); a ``CaseSet`` is returned as it is."""
    if isinstance(name, CaseSet):
        return name
    if name not in CASE_SETS:
        raise ValueError(f"unknown case set {name!r}; choose one of {sorted(CASE_SETS)}")
    return CASE_SETS[name]


def layout_key(case: LabCase, cases: str | CaseSet = "lab"):
    """The case's layout key in case set ``cases``: from the set's layout stream of its ``layout_seed``."""
    chosen = get_case_set(cases)
    return jax.random.fold_in(phase_stream(case.layout_seed, chosen.layout_phase), jnp.uint32(chosen.layout_slot))


@dataclasses.dataclass
class LabSetup:
    """The cases made concrete: stacked params and layouts (leading axis = case), tasks, horizon."""

    env: site.SiteEnv
    cases: tuple
    params: Any
    layouts: Any
    tasks: jnp.ndarray
    num_steps: int
    case_set: CaseSet = CASE_SETS["lab"]


def _case_inputs(env: site.SiteEnv, cases, base: dict | None, num_steps: int | None, case_set_name="lab"):
    """``(setup without layouts, layout keys)``: the validated cases, their stacked params, tasks, horizon."""
    chosen = get_case_set(case_set_name)
    cases = tuple(cases)
    validate_cases(cases)
    params = [case_params(env, c, base) for c in cases]
    stack = lambda trees: jax.tree.map(lambda *x: jnp.stack(x), *trees)  # noqa: E731
    # the key generate_layouts(layout_key(case), 1, ...) would use
    keys = jnp.stack([jax.random.split(layout_key(case, chosen), 1)[0] for case in cases])
    tasks = jnp.array([site.TASKS.index(c.task) for c in cases], jnp.int32)
    horizon = sr.max_steps([float(p.time_limit) for p in params], [float(p.time_step) for p in params])
    return LabSetup(env, cases, stack(params), None, tasks, int(num_steps or horizon), chosen), keys


def build_cases(
    env: site.SiteEnv,
    cases=LAB_CASES,
    base: dict | None = None,
    num_steps: int | None = None,
    case_set: str | CaseSet = "lab",
) -> LabSetup:
    """Validate the cases, make their params and generate each case's (feasible) layout once, on the layouts
    of ``case_set`` (:data:`CASE_SETS`)."""
    setup, keys = _case_inputs(env, cases, base, num_steps, case_set)
    # every case's layout in one vmapped call
    layouts = sl.generate_layouts_from_keys(keys, setup.params.layout, env.layout_config)
    for case, feasible in zip(setup.cases, np.asarray(layouts.feasible)):
        if not feasible:
            raise ValueError(
                f"case {case.name}: its {setup.case_set.name} layout (seed {case.layout_seed}) is infeasible "
                "even after repair"
            )
    return dataclasses.replace(setup, layouts=layouts)


def abstract_cases(
    env: site.SiteEnv,
    cases=LAB_CASES,
    base: dict | None = None,
    num_steps: int | None = None,
    case_set: str | CaseSet = "lab",
) -> LabSetup:
    """:func:`build_cases` with the layouts as shapes only (``jax.ShapeDtypeStruct``), without generating
    them: enough to compile the methods' programs while the layouts are being generated."""
    setup, keys = _case_inputs(env, cases, base, num_steps, case_set)
    return dataclasses.replace(setup, layouts=sl.batched_layout_shapes(keys.shape[0], env.layout_config))


def lab_keys(seed: int, num_cases: int, seeds: int, case_set: str | CaseSet = "lab"):
    """``(keys (C*S,), case index (C*S,))``: case-major, seed ``i`` of case ``c`` = episode
    ``c*STRIDE + offset + i`` of the case set's episode stream (the lab's: the test stream, offset 0)."""
    chosen = get_case_set(case_set)
    if seeds < 1 or seeds > chosen.max_seeds:
        raise ValueError(f"seeds per case must be in [1, {chosen.max_seeds}] in case set {chosen.name}, got {seeds}")
    keys = jnp.concatenate(
        [
            episode_keys(seed, chosen.episode_phase, seeds, start=c * CASE_STRIDE + chosen.episode_offset)
            for c in range(num_cases)
        ]
    )
    return keys, jnp.repeat(jnp.arange(num_cases, dtype=jnp.int32), seeds)


# ------------------------------------------------------------------------------------------------
# methods


def method_from_run(
    env,
    run_dir,
    name: str,
    overrides: list[str] | None = None,
    lookahead: str | None = None,
    features: str | None = None,
    plan_params=None,
) -> sr.Method:
    """A DWA + SARL method from a training run directory (latest checkpoint); ``ValueError`` if none."""
    from training.run import load_run

    if run_dir is None:
        raise ValueError(f"method {name!r} needs a run directory")
    trainer, net_params, step = load_run(run_dir, overrides)
    if step is None:
        raise ValueError(f"{run_dir} has no checkpoint")
    look = lookahead or str(trainer.config.planner.lookahead)
    if plan_params is None:  # the lab's DWA margins (the same mask for every method), the run's discount
        plan_params = sr.make_plan_params(gamma=float(np.asarray(trainer.plan_params.gamma)))
    info = {
        "run": str(run_dir),
        "checkpoint_step": int(step),
        "network": str(trainer.config.planner.network),
        "trained_on": f"{trainer.config.env.scenario} ({trainer.config.env.kinematics})",
        "seed": int(trainer.config.seed),
    }
    # the lookahead scores with the reward the run was trained with (a contextual stage may raise penalties)
    return sr.sarl_method(
        env,
        trainer.network,
        net_params,
        look,
        features or trainer.planner.feature_kinematics,
        plan_params,
        name=name,
        label=METHOD_LABELS.get(name, name),
        info=info,
        reward=sr.reward_model(trainer.base_env_params),
        reverse_speeds=trainer.planner.reverse_speeds,
    )


def ppo_method_from_run(env, run_dir, name: str = "ppo") -> sr.Method:
    """The PPO baseline (:mod:`training.ppo`, Brax) from its run directory: a continuous ``(v, omega)``
    policy with no DWA layer (``brake_only`` is always ``False``); the policy's weights stay traced."""
    try:
        from training import ppo
    except ImportError as error:
        raise ValueError(f"the PPO method needs brax ({error})") from None
    brax_env, config, params = ppo.load_run(run_dir, env)

    def make_policy(weights):
        return ppo.make_policy_fn(brax_env, config, weights)

    steps = Path(run_dir) / "ppo_params_step.txt"
    info = {
        "run": str(run_dir),
        "planner": "ppo",
        "trained_on": str(config.env.scenario),
        "env_steps": int(steps.read_text()) if steps.is_file() else None,
        "seed": int(config.seed),
    }
    return sr.Method(name, METHOD_LABELS.get(name, name), make_policy, params, info)


def run_seed(run_dir) -> int:
    """The training ``seed`` in a run directory's ``config.yaml`` (what tells independently trained runs apart)."""
    from omegaconf import OmegaConf

    path = Path(run_dir) / "config.yaml"
    if not path.is_file():
        raise ValueError(f"{run_dir} is not a training run: {path} is missing")
    return int(OmegaConf.load(path).get("seed", 0))


def run_members(name: str, run_dirs) -> list[tuple[str, str, int | None]]:
    """``[(run directory, method name, seed)]`` of learned method ``name``; ``run_dirs``: ``None``, one directory
    or a list of them.

    One directory keeps the method name ``name`` (seed ``None`` here; the loaded method records its run's). Several
    are independently trained seeds, each its own method ``<name>_seed<k>`` by its config's ``seed`` ``k``;
    ``ValueError`` naming both directories when two share a seed.
    """
    dirs = [] if run_dirs is None else [run_dirs] if isinstance(run_dirs, (str, os.PathLike)) else list(run_dirs)
    if len(dirs) <= 1:
        return [(str(d), name, None) for d in dirs]
    seen: dict[int, str] = {}
    for run_dir in dirs:
        seed = run_seed(run_dir)
        if seed in seen:
            raise ValueError(
                f"{name}: {seen[seed]} and {run_dir} were both trained with seed {seed}; give each seed once"
            )
        seen[seed] = str(run_dir)
    return [(run_dir, f"{name}_seed{seed}", seed) for seed, run_dir in seen.items()]


def sweep_runs(sweep_dir) -> tuple[dict, dict]:
    """``(runs, variants)`` of a finished ``jaxnav sweep`` directory for :func:`load_methods`: ``runs["vanilla"]``
    its generic models (``00_<stage>/seed_*`` of ``stage0: per_seed``, else the shared ``00_<stage>``),
    ``runs["contextual"]`` its runs' final models (``runs/run_<index>``; for ``method: variants``, those of the
    variant named ``contextual``), ``variants`` every other variant's models by name. A grid or random sweep with
    axes has several runs per seed: ``ValueError`` (pass its run directories with ``--contextual``)."""
    root = Path(sweep_dir)
    path = root / "results.json"
    if not path.is_file():
        raise ValueError(f"--sweep {sweep_dir}: no results.json there (not a finished jaxnav sweep directory)")
    summary = json.loads(path.read_text())
    results = summary.get("results") or []
    if (summary.get("sweep") or {}).get("axes"):
        raise ValueError(
            f"--sweep {sweep_dir}: a sweep with axes has several runs per seed; pass the runs you compare with "
            "--contextual RUN_DIR ..."
        )
    missing = [r.get("index") for r in results if not r.get("model") or not (root / r["model"]).is_dir()]
    if missing:
        raise ValueError(f"--sweep {sweep_dir}: runs {missing} have no saved model (runs/run_<index>)")
    groups: dict[str, list[str]] = {}
    for r in results:
        groups.setdefault(r.get("variant") or "contextual", []).append(str(root / r["model"]))
    generic = sorted(
        root.glob("00_*/seed_*"), key=lambda d: int(d.name.split("_")[-1]) if d.name.split("_")[-1].isdigit() else -1
    )
    if not generic:
        generic = [d for d in sorted(root.glob("00_*")) if (d / "config.yaml").is_file()]
    runs = {"vanilla": [str(d) for d in generic] or None, "contextual": groups.pop("contextual", None)}
    return runs, groups


def check_method_names(names) -> list[str]:
    """The method names without repeats, in order; ``ValueError`` naming any unknown one."""
    names = list(dict.fromkeys(names))
    unknown = [n for n in names if n not in LAB_METHODS]
    if unknown:
        raise ValueError(f"unknown lab method(s) {unknown}; choose from {LAB_METHODS}")
    return names


def load_methods(
    env,
    names=LAB_METHODS,
    runs: dict | None = None,
    plan_params=None,
    lookahead: str | None = None,
    overrides: list[str] | None = None,
    variants: dict | None = None,
) -> tuple[list, list[str]]:
    """The named lab methods and the notes on those left out.

    ``variants`` (``{name: [run directories]}``, e.g. a sweep's ablations, :func:`sweep_runs`): more DWA + SARL
    groups after the named methods, each run ``<name>_seed<k>`` in group ``name``.

    ``runs`` maps ``vanilla`` / ``contextual`` (SARL training runs) and ``ppo`` (a :mod:`training.ppo` run) to a
    run directory or a list of them: several are independently trained seeds, one method each
    (:func:`run_members`: ``vanilla_seed<k>``, labelled ``... (seed k)``). Every method's ``info["group"]`` is
    the lab method it belongs to (``info["seed"]``: a learned method's training seed), for
    :mod:`eval.seeds`. A run without a directory, or whose directory has no config or checkpoint, is left out
    with a note naming why.
    """
    names = check_method_names(names)
    runs = dict(runs or {})
    methods, notes = [], []
    for name in names:
        if name == "dwa":
            loaded = [sr.dwa_method(env, plan_params, label=METHOD_LABELS["dwa"])]
        elif name in ("orca", "social_force"):
            loaded = [sr.crowd_robot_method(name, env=env)]
        else:
            members = run_members(name, runs.get(name))
            if not members:
                notes.append(f"{name}: left out (no run directory given; pass --{name} RUN_DIR)")
            loaded = []
            for run_dir, method_name, seed in members:
                try:
                    if name == "ppo":
                        method = ppo_method_from_run(env, run_dir, method_name)
                    else:
                        method = method_from_run(
                            env, run_dir, method_name, overrides, lookahead, plan_params=plan_params
                        )
                except ValueError as error:
                    notes.append(f"{method_name}: left out ({error})")
                    continue
                label = method.label if seed is None else f"{METHOD_LABELS[name]} (seed {seed})"
                loaded.append(dataclasses.replace(method, label=label))
        methods += [dataclasses.replace(m, info={**m.info, "group": name}) for m in loaded]
    for group, run_dirs in (variants or {}).items():
        if group in LAB_METHODS:
            raise ValueError(f"variant {group!r} has the name of a lab method; rename it")
        for run_dir, method_name, seed in run_members(group, list(run_dirs)):
            method_name = method_name if seed is not None else f"{group}_seed{run_seed(run_dir)}"
            try:
                method = method_from_run(env, run_dir, method_name, overrides, lookahead, plan_params=plan_params)
            except ValueError as error:
                notes.append(f"{method_name}: left out ({error})")
                continue
            label = f"DWA+SARL ({group}) (seed {method.info['seed']})"
            methods.append(dataclasses.replace(method, label=label, info={**method.info, "group": group}))
    return methods, notes


# ------------------------------------------------------------------------------------------------
# running


def _metrics_module():
    try:
        from eval import metrics
    except ImportError as error:  # pragma: no cover - only while eval/metrics.py is being written
        raise ValueError(f"eval.metrics is not available ({error}); pass metrics_fn / summarize_fn") from None
    return metrics


def _resolve_metrics(metrics_fn, summarize_fn, thresholds):
    """``eval.metrics``' functions and default thresholds wherever the caller gave none."""
    if metrics_fn is None or summarize_fn is None:
        metrics = _metrics_module()
        metrics_fn = metrics_fn or metrics.episode_metrics
        summarize_fn = summarize_fn or metrics.summarize
        thresholds = metrics.make_thresholds() if thresholds is None else thresholds
    return metrics_fn, summarize_fn, thresholds


@dataclasses.dataclass
class LabResults:
    """Everything :func:`run_lab` measured (host numpy).

    ``metrics[method][case]`` = per-episode metric arrays ``(S,)``; ``summary[method][scope]`` =
    :func:`eval.metrics.summarize` output for scope ``all``, ``scenario1``, ``scenario2`` or a case
    name; ``logs[method]`` = the StepLog (``(C*S, T)``, case-major) when kept.
    """

    cases: tuple
    methods: list  # [{"name", "label", "info"}]
    seeds: int
    seed: int
    num_steps: int
    metrics: dict
    summary: dict
    timing: dict
    notes: list
    thresholds: Any = None
    logs: dict | None = None
    layouts: Any = None
    kind: str = "lab"
    config: dict = dataclasses.field(default_factory=dict)
    phases: dict = dataclasses.field(default_factory=dict)  # wall times: compile_wall_s (all methods), ...

    def method_names(self) -> list[str]:
        return [m["name"] for m in self.methods]


def _chunks(total: int, chunk: int | None):
    size = total if not chunk else max(1, min(int(chunk), total))
    return size, [(start, min(start + size, total)) for start in range(0, total, size)]


def _padded(array, start, stop, size):
    part = array[start:stop]
    if stop - start < size:  # repeat the last row so every chunk has the compiled shape
        part = jnp.concatenate([part, jnp.repeat(part[-1:], size - (stop - start), axis=0)])
    return part


def compile_method(setup: LabSetup, method: sr.Method, keys, index, chunk: int | None = None):
    """``(compiled, size, compile_s)``: one method's rollout program compiled ahead of time for chunks of ``size``."""
    env, steps = setup.env, setup.num_steps

    def program(method_params, params, layouts, tasks, keys, index):
        return sr.site_rollout(env, method.policy(method_params), params, layouts, tasks, keys, steps, index)

    size, _ = _chunks(int(keys.shape[0]), chunk)
    t0 = time.perf_counter()
    compiled = (
        jax.jit(program)
        .lower(method.params, setup.params, setup.layouts, setup.tasks, keys[:size], index[:size])
        .compile()
    )
    return compiled, size, time.perf_counter() - t0


def shared_programs(methods) -> list[int]:
    """For every method, the index of the first method whose compiled program it can run: the same
    ``program_key`` (not ``None``) and params of the same structure, shapes and dtypes."""

    def signature(method):
        leaves, tree = jax.tree.flatten(method.params)
        return tree, tuple((np.shape(x), jnp.result_type(x)) for x in leaves)

    owners, first = [], {}
    for i, method in enumerate(methods):
        key = None if method.program_key is None else (method.program_key, *signature(method))
        owners.append(i if key is None else first.setdefault(key, i))
    return owners


def _metrics_program(metrics_fn, thresholds, program, episodes: int):
    """``metrics_fn`` compiled for the host log of ``episodes`` episodes of a compiled rollout ``program``
    (so the scoring thread starts without compiling)."""
    log = jax.tree.map(lambda s: jax.ShapeDtypeStruct((episodes,) + s.shape[1:], s.dtype), program.out_info)
    return jax.jit(metrics_fn).lower(log, thresholds).compile()


def default_compile_workers(num_methods: int) -> int:
    """Threads :func:`compile_methods` uses by default (see there)."""
    if jax.default_backend() == "cpu":
        return 1
    return max(1, min(int(num_methods), os.cpu_count() or 1))


def compile_methods(setup: LabSetup, methods, keys, index, chunk: int | None = None, workers: int | None = None):
    """:func:`compile_method` for every method, ``workers`` at a time in threads (XLA compiles outside the
    GIL, so on an accelerator host the programs of several methods build side by side). Returns the
    results in method order. Default: one at a time on the CPU backend (XLA's CPU compiler already uses
    the cores: three threads on the 2-core dev machine took 68 s against 56 s one by one), else one
    thread per method up to the core count."""
    methods = list(methods)
    owners = shared_programs(methods)
    unique = sorted(set(owners))
    workers = default_compile_workers(len(unique)) if workers is None else max(1, int(workers))
    if workers <= 1 or len(unique) <= 1:
        built = {i: compile_method(setup, methods[i], keys, index, chunk) for i in unique}
    else:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            built = dict(zip(unique, pool.map(lambda i: compile_method(setup, methods[i], keys, index, chunk), unique)))
    return [built[owner] for owner in owners]


def roll_method(
    setup: LabSetup,
    method: sr.Method,
    keys,
    index,
    chunk: int | None = None,
    advance: Callable[[int], None] | None = None,
    compiled=None,
) -> tuple[StepLog, dict]:
    """One method on every (case, seed): one program compiled ahead of time (or ``compiled``, the result
    of :func:`compile_method`), run in equal chunks.

    Returns the host StepLog (case-major) and the timing (compile and run apart).
    """
    compiled, size, compile_s = compile_method(setup, method, keys, index, chunk) if compiled is None else compiled
    _, spans = _chunks(int(keys.shape[0]), size)
    logs, run_s = [], 0.0
    for start, stop in spans:
        t0 = time.perf_counter()
        log = jax.block_until_ready(
            compiled(
                method.params,
                setup.params,
                setup.layouts,
                setup.tasks,
                _padded(keys, start, stop, size),
                _padded(index, start, stop, size),
            )
        )
        run_s += time.perf_counter() - t0
        logs.append(sr.take_episodes(jax.device_get(log), np.arange(stop - start)))
        if advance:
            advance(stop - start)
    log = sr.concat_logs(logs)
    episodes = int(keys.shape[0])
    timing = {
        "episodes": episodes,
        "chunk": size,
        "chunks": len(spans),
        "num_steps": setup.num_steps,
        "compile_s": compile_s,
        "run_s": run_s,
        "active_steps": int(np.asarray(log.active).sum()),
        "episodes_per_s": episodes / max(run_s, 1e-9),
        "steps_per_s": episodes * setup.num_steps / max(run_s, 1e-9),
    }
    return log, timing


def _split_metrics(metrics: dict, num_cases: int, seeds: int) -> list[dict]:
    return [{k: np.asarray(v).reshape(num_cases, seeds)[c] for k, v in metrics.items()} for c in range(num_cases)]


def _pool(parts: list[dict]) -> dict:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def score_log(
    log: StepLog, cases, seeds: int, thresholds, metrics_fn: Callable, summarize_fn: Callable, compiled_metrics=None
):
    """Per-case metric arrays ``{case: {metric: (S,)}}`` and summaries of every scope of one method's
    case-major log: ``all``, ``scenario1`` / ``scenario2``, ``task:<name>`` and each case.
    ``compiled_metrics``: ``metrics_fn`` already compiled for this log's shapes (else jitted here)."""
    metrics = compiled_metrics if compiled_metrics is not None else jax.jit(metrics_fn)
    metric = {k: np.asarray(v) for k, v in metrics(log, thresholds).items()}
    parts = _split_metrics(metric, len(cases), int(seeds))
    scopes = {"all": _pool(parts)}
    for s in SCENARIOS:
        chosen = [p for c, p in zip(cases, parts) if c.scenario == s]
        if chosen:
            scopes[f"scenario{s}"] = _pool(chosen)
    pooled = scopes["all"]
    for t in np.unique(pooled["task"]):
        scopes[f"task:{site.TASKS[int(t)]}"] = {k: v[pooled["task"] == t] for k, v in pooled.items()}
    scopes.update({c.name: p for c, p in zip(cases, parts)})
    return (
        {c.name: p for c, p in zip(cases, parts)},
        {scope: summarize_fn(values) for scope, values in scopes.items()},
    )


def run_lab(
    methods,
    cases=LAB_CASES,
    seeds: int = 100,
    thresholds=None,
    *,
    env=None,
    setup: LabSetup | Future | None = None,
    seed: int = 0,
    chunk: int | None = None,
    progress: bool = False,
    keep_logs: bool = False,
    notes: list[str] | None = None,
    metrics_fn: Callable | None = None,
    summarize_fn: Callable | None = None,
    num_steps: int | None = None,
    base: dict | None = None,
    compile_workers: int | None = None,
    case_set: str | CaseSet = "lab",
) -> LabResults:
    """Every method on every case x ``seeds`` test seeds; per-case, per-scenario and overall metrics.

    ``methods``: :class:`eval.site_rollout.Method` objects (see :func:`load_methods`). ``thresholds``:
    :func:`eval.metrics.make_thresholds` (default thresholds if ``None``). ``chunk`` splits each
    method's episodes into equal batches (one compilation; bounds memory, feeds the progress bar).
    ``metrics_fn`` / ``summarize_fn`` default to :func:`eval.metrics.episode_metrics` / ``summarize``.
    Every method's program is compiled first, ``compile_workers`` at a time (default
    :func:`default_compile_workers`); with more than one, and no ``setup`` given, the programs compile
    against the layouts' shapes while the layouts are generated. ``setup`` may also be a
    :class:`concurrent.futures.Future` of :func:`build_cases` for ``cases`` (started before the methods were
    loaded, say): the programs then compile while it finishes. Wall times go to ``phases``
    (``build_cases_s``: until the cases were ready; ``compile_wall_s``: from the start of the build when the
    two overlap).
    """
    methods = list(methods)
    if not methods:
        raise ValueError("no methods to run" + (f" ({'; '.join(notes)})" if notes else ""))
    names = [m.name for m in methods]
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate method names {names}")
    metrics_fn, summarize_fn, thresholds = _resolve_metrics(metrics_fn, summarize_fn, thresholds)
    workers = compile_workers or default_compile_workers(len(methods))
    phases = {"methods": len(methods), "compile_workers": workers}
    pending_setup, setup = (setup, None) if isinstance(setup, Future) else (None, setup)
    cases = setup.cases if setup is not None else tuple(cases)
    chosen = setup.case_set if setup is not None else get_case_set(case_set)
    keys, index = lab_keys(seed, len(cases), int(seeds), chosen)
    owners = shared_programs(methods)
    phases["programs"] = len(set(owners))
    t0 = time.perf_counter()
    compiled, compiled_metrics = None, None
    if setup is None:
        env = make_lab_env() if env is None else env

        def built() -> LabSetup:
            ready = (
                pending_setup.result()
                if pending_setup is not None
                else build_cases(env, cases, base, num_steps, chosen)
            )
            if tuple(ready.cases) != tuple(cases) or ready.case_set != chosen:
                raise ValueError("the pending setup was built for other cases or another case set")
            phases["build_cases_s"] = time.perf_counter() - t0
            return ready

        if workers > 1:  # compile against the layouts' shapes while the layouts are generated
            abstract = abstract_cases(env, cases, base, num_steps, chosen)
            with ThreadPoolExecutor(max_workers=workers) as pool:
                pending = {
                    i: pool.submit(compile_method, abstract, methods[i], keys, index, chunk)
                    for i in sorted(set(owners))
                }
                scoring = pool.submit(
                    lambda: _metrics_program(metrics_fn, thresholds, pending[0].result()[0], int(keys.shape[0]))
                )
                setup = built()
                compiled = [pending[owner].result() for owner in owners]
                compiled_metrics = scoring.result()
        else:
            setup = built()
    cases = setup.cases
    per_method, summary, timing, logs = {}, {}, {}, {}

    bar = None
    if progress:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
        bar.start()
    try:
        if compiled is None:
            t0 = time.perf_counter()
            compiled = compile_methods(setup, methods, keys, index, chunk, workers)
        phases["compile_wall_s"] = time.perf_counter() - t0  # the case building included when overlapped

        def score(log):  # on the scoring thread, while the next method rolls out
            t0 = time.perf_counter()
            return (
                score_log(log, cases, int(seeds), thresholds, metrics_fn, summarize_fn, compiled_metrics),
                time.perf_counter() - t0,
            )

        t0 = time.perf_counter()
        with ThreadPoolExecutor(max_workers=1) as scorer:
            scored = {}
            for method, program, owner in zip(methods, compiled, owners):
                task = bar.add_task(f"{method.label}", total=int(keys.shape[0])) if bar else None
                advance = (lambda n, t=task: bar.advance(t, n)) if bar else None
                log, timing[method.name] = roll_method(setup, method, keys, index, chunk, advance, program)
                if methods[owner] is not method:  # compile_s is then the shared program's
                    timing[method.name]["program_of"] = methods[owner].name
                scored[method.name] = scorer.submit(score, log)
                if keep_logs:
                    logs[method.name] = log
            for name, future in scored.items():
                (per_method[name], summary[name]), timing[name]["metrics_s"] = future.result()
        phases["rollouts_and_metrics_s"] = time.perf_counter() - t0
    finally:
        if bar:
            bar.stop()
    return LabResults(
        cases=tuple(cases),
        methods=[{"name": m.name, "label": m.label, "info": dict(m.info)} for m in methods],
        seeds=int(seeds),
        seed=int(seed),
        num_steps=setup.num_steps,
        metrics=per_method,
        summary=summary,
        timing=timing,
        phases=phases,
        notes=list(notes or []),
        thresholds=thresholds,
        logs=logs if keep_logs else None,
        layouts=jax.device_get(setup.layouts),
        config={
            "max_workers": setup.env.max_workers,
            "sensing": setup.env.sensing,
            "num_clutter_entities": setup.env.num_clutter_entities,
            "case_stride": CASE_STRIDE,
            "site_overrides": dict(base or {}),
            "case_set": chosen.name,
            "layout_phase": chosen.layout_phase,
            "layout_slot": chosen.layout_slot,
            "phase": chosen.episode_phase,
            "phase_id": PHASES[chosen.episode_phase],
            "episode_offset": chosen.episode_offset,
            "dwa_defaults": dict(DWA_DEFAULTS),
            "layout_config": dataclasses.asdict(setup.env.layout_config),
        },
    )


# ------------------------------------------------------------------------------------------------
# CrowdNav table


def crowdnav_methods(runs: dict, include_orca: bool = True, overrides: list[str] | None = None):
    """``(env, params, methods, notes)`` for CrowdNav: each named run's SARL (its own env and planner) and the
    ORCA robot. All runs must share the env of the first loadable one."""
    from training.run import load_run

    env = params = None
    methods, notes = [], []
    for name, run_dir in runs.items():
        try:
            trainer, net_params, step = load_run(run_dir, overrides)
        except ValueError as error:
            notes.append(f"{name}: left out ({error})")
            continue
        if env is None:
            env, params = trainer.env, trainer.env_params
        planner = trainer.planner
        info = {
            "run": str(run_dir),
            "checkpoint_step": int(step),
            "lookahead": planner.lookahead_mode,
            "network": str(trainer.config.planner.network),
        }

        def make_policy(method_params, planner=planner, trainer=trainer):
            plan, weights = method_params

            def policy(key, state, obs, p):
                del key, obs
                decision = planner.act(weights, plan, trainer.env, state, p, None)
                return decision.action, sr.brake_only(decision.admissible)

            return policy

        methods.append(sr.Method(name, f"SARL ({name})", make_policy, (trainer.plan_params, net_params), info))
    if include_orca and env is not None:
        if env.kinematics_model != "holonomic":
            notes.append("orca: left out (CrowdNav's ORCA robot is holonomic)")
        else:
            methods.append(sr.crowdnav_orca_method())
    return env, params, methods, notes


def _crowdnav_columns(metric: dict, time_limit: float) -> dict:
    """CrowdNav's danger frequency and mean gap in danger (:func:`eval.metrics.crowdnav_table`), as entries."""
    from eval.metrics import crowdnav_table

    table = crowdnav_table(metric, time_limit)
    danger_steps = int(np.asarray(metric["danger_steps"]).sum())
    entry = lambda value, n: {"value": float(value), "low": None, "high": None, "n": n, "kind": "crowdnav"}  # noqa: E731
    return {
        "danger_frequency": entry(table["danger_frequency"], int(table["episodes"])),
        "min_gap_in_danger": entry(table["mean_min_distance_in_danger"], danger_steps),
    }


def run_crowdnav(
    env,
    params,
    methods,
    episodes: int = 500,
    seed: int = 0,
    thresholds=None,
    *,
    keep_logs: bool = False,
    notes: list[str] | None = None,
    metrics_fn=None,
    summarize_fn=None,
    progress: bool = False,
) -> LabResults:
    """The methods on ``episodes`` CrowdNav test episodes (:func:`jaxnav.seeding.episode_keys`), scored with
    the lab's metrics code (workers = humans, no clutter)."""
    methods = list(methods)
    if not methods:
        raise ValueError("no methods to run" + (f" ({'; '.join(notes)})" if notes else ""))
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    metrics_fn, summarize_fn, thresholds = _resolve_metrics(metrics_fn, summarize_fn, thresholds)
    from envs.crowdnav import max_steps

    steps = max_steps(params)
    keys = episode_keys(seed, "test", episodes)
    per_method, summary, timing, logs = {}, {}, {}, {}
    for method in methods:
        program = jax.jit(lambda mp, k, m=method: sr.crowdnav_rollout(env, m.policy(mp), params, k, steps))
        t0 = time.perf_counter()
        compiled = program.lower(method.params, keys).compile()
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        log = jax.device_get(jax.block_until_ready(compiled(method.params, keys)))
        run_s = time.perf_counter() - t0
        metric = {k: np.asarray(v) for k, v in jax.jit(metrics_fn)(log, thresholds).items()}
        per_method[method.name] = {"crowdnav": metric}
        summary[method.name] = {"all": {**summarize_fn(metric), **_crowdnav_columns(metric, float(params.time_limit))}}
        timing[method.name] = {
            "episodes": episodes,
            "num_steps": steps,
            "compile_s": compile_s,
            "run_s": run_s,
            "episodes_per_s": episodes / max(run_s, 1e-9),
            "steps_per_s": episodes * steps / max(run_s, 1e-9),
        }
        if progress:
            print(f"  {method.label}: {episodes} episodes in {run_s:.2f} s (+{compile_s:.1f} s compile)")
        if keep_logs:
            logs[method.name] = log
    return LabResults(
        cases=(),
        methods=[{"name": m.name, "label": m.label, "info": dict(m.info)} for m in methods],
        seeds=int(episodes),
        seed=int(seed),
        num_steps=steps,
        metrics=per_method,
        summary=summary,
        timing=timing,
        notes=list(notes or []),
        thresholds=thresholds,
        logs=logs if keep_logs else None,
        kind="crowdnav",
        config={
            "scenario": env.scenario,
            "max_humans": env.max_humans,
            "kinematics": env.kinematics_model,
            "phase": "test",
            "time_limit": float(params.time_limit),
            "time_step": float(params.time_step),
        },
    )


# ------------------------------------------------------------------------------------------------
# tables


def _value(entry) -> dict | None:
    if entry is None:
        return None
    return {
        k: (float(entry[k]) if isinstance(entry.get(k), (int, float, np.floating, np.integer)) else entry.get(k))
        for k in ("value", "low", "high", "n", "kind")
    }


def table_rows(results: LabResults, table: str = "I", scope: str = "all") -> list[dict]:
    """Rows ``{"method", "label", metric: {"value", "low", "high", "n", "kind"} | None, "paper": {...}}``."""
    if table not in TABLES:
        raise ValueError(f"unknown table {table!r}; choose one of {sorted(TABLES)}")
    rows = []
    for m in results.methods:
        summary = results.summary[m["name"]].get(scope)
        if summary is None:
            raise ValueError(f"no results for scope {scope!r}; have {sorted(results.summary[m['name']])}")
        row = {"method": m["name"], "label": m["label"]}
        for key, _ in TABLES[table]:
            row[key] = _value(summary.get(key))
        paper = PAPER.get(m["name"], {}) if results.kind == "lab" and scope == "all" else {}
        row["paper"] = {key: paper[key] for key, _ in TABLES[table] if key in paper}
        rows.append(row)
    return rows


def format_value(entry, digits: int = 2) -> str:
    """``0.83 [0.80, 0.86]`` (``-`` when missing or undefined)."""
    if entry is None or entry.get("value") is None or not np.isfinite(entry["value"]):
        return "-"
    text = f"{entry['value']:.{digits}f}"
    low, high = entry.get("low"), entry.get("high")
    if low is not None and high is not None and np.isfinite(low) and np.isfinite(high):
        text += f" [{low:.{digits}f}, {high:.{digits}f}]"
    return text


_DIGITS = {"discomfort_frequency": 3, "min_gap_in_danger": 3}


def _markdown_grid(head: list[str], body: list[list[str]]) -> str:
    """A Markdown table: the first column left-aligned, the others right-aligned."""
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join([" --- "] + [" ---: "] * (len(head) - 1)) + "|"]
    return "\n".join(lines + ["| " + " | ".join(cells) + " |" for cells in body])


def markdown_table(results: LabResults, table: str = "I", scope: str = "all", paper: bool = True) -> str:
    """The table in Markdown: each number with its 95% CI; the paper's value alongside where it has one."""
    columns = TABLES[table]
    rows = table_rows(results, table, scope)
    show_paper = paper and any(r["paper"] for r in rows)
    head = (
        ["Method"]
        + [label for _, label in columns]
        + (["Paper (" + " / ".join(l for _, l in columns) + ")"] if show_paper else [])
    )
    body = []
    for r in rows:
        cells = [r["label"]] + [format_value(r[key], _DIGITS.get(key, 2)) for key, _ in columns]
        if show_paper:
            cells.append(" / ".join(f"{r['paper'][k]:.2f}" for k, _ in columns if k in r["paper"]) or "-")
        body.append(cells)
    return _markdown_grid(head, body)


def seed_table_rows(results: LabResults, table: str = "I", scope: str = "all") -> list[dict]:
    """Rows of the table over training seeds (:func:`eval.seeds.over_seeds`), one per method group:
    ``{"group", "label", "seeds", metric: entry | None}``; ``seeds``: how many of the group's methods carry a
    training seed (``None`` for a scripted method)."""
    from eval import seeds

    columns = TABLES[table]
    summary = seeds.over_seeds(results, scope, [key for key, _ in columns])
    by_name = {m["name"]: m for m in results.methods}
    rows = []
    for group, members in seeds.groups(results).items():
        trained = [name for name in members if "seed" in by_name[name]["info"]]
        label = by_name[members[0]]["label"] if len(members) == 1 else METHOD_LABELS.get(group, f"DWA+SARL ({group})")
        row = {"group": group, "label": label, "seeds": len(trained) or None}
        rows.append(row | {key: summary[group].get(key) for key, _ in columns})
    return rows


def format_seed_value(entry, seeds: int | None, digits: int = 2) -> str:
    """:func:`format_value`, with ``(n=k)`` appended when only ``k`` of the group's ``seeds`` had a finite value."""
    text = format_value(entry, digits)
    if entry and entry.get("kind") == "seeds" and seeds and entry["n"] < seeds:
        text += f" (n={entry['n']})"
    return text


def markdown_paired_table(paired: dict, tables=("I", "II")) -> str:
    """Paired differences over seeds in Markdown (``{"a-b": {metric: entry}}``, as
    :func:`eval.seeds.paired_differences` gives them per pair): each mean difference with its 95% t interval and
    the number of seeds paired."""
    columns = [column for table in tables for column in TABLES[table]]
    body = [
        [pair.replace("-", " - ")]
        + [
            f"{format_value(diff.get(key), _DIGITS.get(key, 2))} (n={(diff.get(key) or {}).get('n', 0)})"
            for key, _ in columns
        ]
        for pair, diff in paired.items()
    ]
    return _markdown_grid(["Difference"] + [label for _, label in columns], body)


def markdown_seed_table(results: LabResults, table: str = "I", scope: str = "all") -> str:
    """The table over training seeds in Markdown: per method group the mean over its seeds with a 95% Student-t
    interval over them (a group of one method: its interval over episodes) and the number of seeds."""
    columns = TABLES[table]
    body = [
        [r["label"], str(r["seeds"] or "-")]
        + [format_seed_value(r[key], r["seeds"], _DIGITS.get(key, 2)) for key, _ in columns]
        for r in seed_table_rows(results, table, scope)
    ]
    return _markdown_grid(["Method", "Seeds"] + [label for _, label in columns], body)


def csv_rows(results: LabResults, table: str = "I", scope: str = "all") -> list[list]:
    """Flat rows (header first): method, label, then value / low / high / n per metric, then paper values."""
    columns = TABLES[table]
    header = ["method", "label"] + [f"{key}_{part}" for key, _ in columns for part in ("value", "low", "high", "n")]
    header += [f"paper_{key}" for key, _ in columns]
    out = [header]
    for r in table_rows(results, table, scope):
        line = [r["method"], r["label"]]
        for key, _ in columns:
            entry = r[key] or {}
            line += [entry.get("value"), entry.get("low"), entry.get("high"), entry.get("n")]
        line += [r["paper"].get(key) for key, _ in columns]
        out.append(line)
    return out


def scopes(results: LabResults) -> list[str]:
    """The summary scopes present, overall first."""
    first = results.summary[results.methods[0]["name"]]
    head = [s for s in ("all", "scenario1", "scenario2") if s in first] + [s for s in first if s.startswith("task:")]
    return head + [c.name for c in results.cases]


def save_layout_preview(results: LabResults, path: str | Path) -> Path:
    """A gallery of the cases' layouts (one per case) as a PNG."""
    from envs import render

    render.render_gallery(results.layouts, path, titles=[c.name for c in results.cases])
    return Path(path)


def run_job(
    methods,
    runs: dict[str, str | list[str] | None],
    *,
    case_names=None,
    base: dict | None = None,
    lookahead: str | None = None,
    num_steps: int | None = None,
    seeds: int = 100,
    seed: int = 0,
    chunk: int | None = None,
    keep_logs: bool = False,
    compile_workers: int | None = None,
    progress: bool = True,
    log: Callable[[str], None] = print,
    case_set: str = "lab",
    variants: dict | None = None,
):
    """The whole lab job behind ``jaxnav eval lab``: check the inputs, build the cases' layouts on a thread
    while the methods load and compile (neither needs the other), then :func:`run_lab`.

    ``methods``: method names (:func:`check_method_names`); ``runs``: the run directory of each learned method
    (``vanilla``, ``contextual``, ``ppo``), or a list of independently trained seeds' directories
    (:func:`run_members`; ``None``: left out with a note); ``case_names``: a subset of
    :data:`LAB_CASES` by name (default all); ``base``: site-parameter overrides for every case; ``case_set``: the
    layouts and episodes the cases are drawn on (:data:`CASE_SETS`: ``lab``, the test set; ``validation``, for
    tuning; ``holdout``, the second reporting set); ``variants``: more DWA + SARL groups by name (a sweep's
    ablations, :func:`sweep_runs`). Returns the
    :func:`run_lab` results, with ``load_methods_s`` and ``run_lab_s`` added to ``results.phases``.
    """
    if seeds < 1:
        raise ValueError(f"--seeds must be >= 1, got {seeds}")
    chosen = get_case_set(case_set)
    cases = LAB_CASES
    if case_names:
        known = {c.name: c for c in LAB_CASES}
        unknown = [n for n in case_names if n not in known]
        if unknown:
            raise ValueError(f"unknown lab case(s) {unknown}; known: {sorted(known)}")
        cases = tuple(known[n] for n in case_names)
    base = base or {}
    for name in check_method_names(methods):
        if name in RUN_METHODS:
            run_members(name, runs.get(name))  # two runs of one seed fail here, before any work
    for name, run_dirs in (variants or {}).items():
        run_members(name, list(run_dirs))
    started = time.perf_counter()
    env = make_lab_env()
    if base:
        case_params(env, cases[0], base)  # unknown or invalid site parameters fail here, before any work
    overlapped = (compile_workers or default_compile_workers(len(methods))) > 1

    def build():  # overlapped: the layouts' shapes first (run_lab compiles against them), then the layouts
        if overlapped:
            sl.layout_shapes(env.layout_config)
        return build_cases(env, cases, base, num_steps, chosen)

    builder = ThreadPoolExecutor(max_workers=1)
    setup = builder.submit(build)
    try:
        loaded_methods, notes = load_methods(env, methods, runs, lookahead=lookahead, variants=variants)
        for note in notes:
            log(f"note: {note}")
        loaded = time.perf_counter()
        log(
            f"building {len(cases)} {chosen.name} cases (one feasible layout each) and compiling "
            f"{len(set(shared_programs(loaded_methods)))} programs for {len(loaded_methods)} methods ..."
        )
        results = run_lab(
            loaded_methods,
            cases=cases,
            env=env,
            num_steps=num_steps,
            seeds=seeds,
            seed=seed,
            chunk=chunk,
            progress=progress,
            notes=notes,
            keep_logs=keep_logs,
            compile_workers=compile_workers,
            base=base,
            setup=setup,
            case_set=chosen,
        )
    finally:
        builder.shutdown(wait=True)
    results.phases.update(load_methods_s=loaded - started, run_lab_s=time.perf_counter() - loaded)
    return results
