"""Imitation learning from ORCA, then deep V-learning, for the lookahead value network (CrowdNav's SARL recipe).

The recipe is CrowdNav's ``train.py`` (see ``../shared/reference/crowdnav.md`` section 4), with episodes
played ``parallel_envs`` at a time instead of one by one:

* **IL**: ORCA demonstrations (safety space 0.15) on train seeds; every transition of an episode that
  ends in success or collision is stored with its discounted return; ``epochs`` shuffled passes of
  minibatch regression.
* **RL**: each iteration plays ``parallel_envs`` epsilon-greedy episodes (epsilon decays linearly per
  episode index), stores their transitions with TD targets ``r + gamma_bar V_target(s')`` frozen at
  insertion (``r`` on the last step), then takes ``updates_per_iteration`` minibatch steps. The target
  network is refreshed every ``target_update_interval`` episodes. Timeout episodes are never stored.

A whole RL iteration (collection, targets, insertion, updates) is one jitted function of the
:class:`TrainState`, and its randomness is ``fold_in(seed, iteration)``: a run is a function of its
config and seed, and resuming from a checkpoint gives the same parameters as never stopping.

``rl.algorithm: parallel`` is the same value learning at GPU scale (docs/differences.md says what departs from
CrowdNav and why): ``parallel_envs`` (thousands of) environments keep running across iterations, an env that
finishes starts its next train episode at once, so no step waits for the longest episode of a batch. Each
iteration plays ``rollout_steps`` steps of every env with the epsilon-greedy lookahead policy, stores every step
with its TD(``td_lambda``) target (bootstrapped from the acting model's values; a timeout is bootstrapped from its
last state instead of being discarded) and takes ``updates_per_iteration`` minibatch steps from the memory. The
environments are part of the :class:`TrainState`, so a checkpoint resumes mid-episode exactly.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from omegaconf import DictConfig, OmegaConf

from envs.crowdnav import CrowdNavEnv, max_steps
from envs.dwa import moving_goal_dwa
from envs.episodes import crowdnav_summary, site_summary
from envs.policies import orca_robot_action
from jaxnav import geometry, value_networks
from jaxnav.planner import Planner, PlannerParams, discount
from jaxnav.seeding import PHASES, episode_keys, layout_pool_key
from jaxnav.types import ObservableAgents, make_robot
from training import checkpoint, replay, rollout, shift
from training.config import structured


@struct.dataclass
class RunHyper:
    """The traced hyperparameters of one run: a sweep vmaps a batch of them over one compiled program.

    ``env_overrides`` maps dotted env-param paths (``collision_penalty``, ``sensor.position_noise_std``)
    to values that replace the config's for this run (see :func:`apply_env_overrides`).
    """

    seed: jnp.ndarray  # () int32
    learning_rate: jnp.ndarray  # () RL learning rate
    kl_weight: jnp.ndarray  # () the policy-shift penalty lambda
    env_overrides: dict = struct.field(default_factory=dict)


@struct.dataclass
class TrainState:
    net_params: Any
    target_params: Any
    opt_state: Any
    memory: replay.ReplayMemory
    episodes: jnp.ndarray  # () int32, RL episodes played (parallel: finished)
    iteration: jnp.ndarray  # () int32, RL iterations done
    env_steps: jnp.ndarray  # () int32, RL env steps played
    envs: Any = None  # parallel: the running environments (rollout.EnvCarry); episodic: None


def apply_env_overrides(env_params, overrides: dict):
    """``env_params`` with the dotted-path leaves in ``overrides`` replaced (values may be traced)."""
    for path, value in overrides.items():
        env_params = _replace_path(env_params, path.split("."), value)
    return env_params


def _replace_path(node, parts, value):
    name = parts[0]
    if not hasattr(node, name):
        raise ValueError(f"unknown env parameter {name!r} in override path")
    if len(parts) == 1:
        old = getattr(node, name)
        return node.replace(**{name: jnp.broadcast_to(jnp.asarray(value, jnp.asarray(old).dtype), jnp.shape(old))})
    return node.replace(**{name: _replace_path(getattr(node, name), parts[1:], value)})


def make_optimizer(name: str, learning_rate: float, momentum: float):
    if name == "sgd":
        return optax.sgd(learning_rate, momentum=momentum if momentum > 0 else None)
    if name == "adam":
        return optax.adam(learning_rate)
    raise ValueError(f"unknown optimizer {name!r}")


def rl_iterations(rl, budget: int | None = None) -> int:
    """RL iterations of a run: ``budget`` (default the config's) is RL episodes (episodic) or env steps (parallel)."""
    if budget is None:
        budget = rl.env_steps if rl.algorithm == "parallel" else rl.episodes
    return math.ceil(budget / iteration_size(rl))


def iteration_size(rl) -> int:
    """What one RL iteration adds to the budget's unit: episodes (episodic) or env steps (parallel)."""
    return rl.parallel_envs * (rl.rollout_steps if rl.algorithm == "parallel" else 1)


def make_planner_params(values: dict) -> PlannerParams:
    names = set(PlannerParams.__dataclass_fields__)
    unknown = set(values) - names
    if unknown:
        raise ValueError(f"unknown planner parameter(s) {sorted(unknown)}; known: {sorted(names)}")
    return PlannerParams(**{k: jnp.asarray(v, jnp.float32) for k, v in values.items()})


def build_env(config: DictConfig, pool_phase: str | None = "train"):
    """The env object and its params for ``config.env``; a site env gets a layout pool drawn from
    ``pool_phase``'s own stream (train, val and test pools never share a layout)."""
    cfg = config.env
    params = OmegaConf.to_container(cfg.params, resolve=True)
    if cfg.scenario != "site":
        env = CrowdNavEnv(max_humans=cfg.max_workers, scenario=cfg.scenario, kinematics_model=cfg.kinematics)
        return env, env.make_params(**params)
    from envs.site import SiteEnv

    site = cfg.site
    env = SiteEnv(
        max_workers=cfg.max_workers,
        num_clutter_entities=site.num_clutter_entities,
        sensing_on=site.sensing,
        tasks=tuple(site.tasks),
        occlusion=site.occlusion,
    )
    env_params = env.make_params(**params)
    if pool_phase is not None:
        env_params = env.with_layout_pool(env_params, layout_pool_key(config.seed, pool_phase), site.layout_pool)
    return env, env_params


def build_planner(config: DictConfig, env):
    options = OmegaConf.to_container(config.planner.network_options, resolve=True)
    if "dtype" in options:
        options["dtype"] = jnp.dtype(options["dtype"])
    network = value_networks.make_value_network(config.planner.network, **options)
    kin = env.kinematics_model
    planner = Planner(
        kinematics=kin,
        candidates=config.planner.candidates,
        lookahead=config.planner.lookahead,
        network=network,
        lattice_speeds=config.planner.lattice_speeds,
        lattice_omegas=config.planner.lattice_omegas,
        reverse_speeds=config.planner.reverse_speeds,
        value_backend=config.planner.value_backend,
    )
    params = make_planner_params(OmegaConf.to_container(config.planner.params, resolve=True))
    return planner, params


class Trainer:
    """Everything static about one training setup, and its jitted programs.

    Works on CrowdNav crossing and on the construction site (``env.scenario: site``). The traced
    per-run values (seed, RL learning rate, KL weight, env-param overrides) enter the jitted programs
    as a :class:`RunHyper`, so a sweep can vmap one program over a batch of runs; by default they
    come from the config.
    """

    def __init__(self, config: DictConfig | dict):
        self.config = structured(config)
        cfg = self.config
        self.site = cfg.env.scenario == "site"
        # the site's layout pools are generated on first use (phase_params): loading a run for evaluation
        # elsewhere (the lab) needs only the network, planner and shapes
        self.env, self._base_params = build_env(cfg, None)
        self._phase_params = {} if self.site else {phase: self._base_params for phase in PHASES}
        self.planner, self.plan_params = build_planner(cfg, self.env)
        self.network = self.planner.network
        self.gamma_bar = discount(self.plan_params, self._base_params)
        self.num_steps = max_steps(self._base_params)
        self.clutter = geometry.empty_clutter()
        # the learning rate multiplies the updates (so it can be traced): optax's sgd / adam scale by -lr
        # last, so a unit-rate optimizer times lr is the same update, bit for bit
        self.rl_optimizer = make_optimizer(cfg.rl.optimizer, 1.0, cfg.rl.momentum)
        self.il_optimizer = make_optimizer(cfg.imitation.optimizer, cfg.imitation.learning_rate, cfg.imitation.momentum)
        self.target_every = max(1, cfg.rl.target_update_interval // cfg.rl.parallel_envs)
        self.mesh = _env_mesh(cfg)
        self._collect_greedy = jax.jit(self._greedy_trajectories)
        self._collect_demos = jax.jit(self._demo_trajectories)
        self._insert = jax.jit(self._insert_returns)
        self._rl_iteration = jax.jit(self.rl_iteration)
        # the initial state comes out of a jitted program too: arrays made eagerly are uncommitted, the
        # iteration's outputs are committed, and the mismatch made the second iteration compile again
        self._init_state = jax.jit(self.init_train_state)
        self._epoch_programs = {}  # one compiled IL epoch per number of minibatches

    # ------------------------------------------------------------------ pieces

    def default_hyper(self) -> RunHyper:
        return RunHyper(
            seed=jnp.int32(self.config.seed),
            learning_rate=jnp.float32(self.config.rl.learning_rate),
            kl_weight=jnp.float32(self.config.kl.weight),
            env_overrides={},
        )

    @property
    def base_env_params(self):
        """The config's env params without a layout pool (cheap: what evaluation elsewhere needs)."""
        return self._base_params

    @property
    def env_params(self):
        """The training phase's env params (on the site with its layout pool, generated on first use)."""
        return self.phase_params("train")

    def phase_params(self, phase: str):
        """Env params of a phase; on the site each phase draws its layouts from its own pool."""
        if phase not in PHASES:
            raise ValueError(f"unknown phase {phase!r}; choose one of {sorted(PHASES)}")
        if phase not in self._phase_params:
            # first use may come while a program is traced: the pool is made eagerly, from the config alone
            with jax.ensure_compile_time_eval():
                self._phase_params[phase] = build_env(self.config, phase)[1]
        return self._phase_params[phase]

    def run_params(self, hyper: RunHyper | None, phase: str = "train"):
        base = self.phase_params(phase)
        return base if hyper is None else apply_env_overrides(base, hyper.env_overrides)

    def featurize(self, state):
        obs = self.env.observe(state)
        return value_networks.network_input(self.network, obs.robot, obs.humans, self.planner.feature_kinematics)

    def init_net_params(self, key):
        return value_networks.init_params(self.network, key, self.env.max_workers if self.site else self.env.max_humans)

    def state_clutter(self, state, env_params):
        """The clutter the planner's DWA mask sees: the site's map, none in CrowdNav."""
        return self.env.clutter(state, env_params) if self.site else self.clutter

    def decide(self, net_params, state, key=None, epsilon=0.0, env_params=None, reference_params=None):
        env_params = self.env_params if env_params is None else env_params
        return self.planner.act(
            net_params,
            self.plan_params,
            self.env,
            state,
            env_params,
            self.state_clutter(state, env_params),
            key=key,
            epsilon=epsilon,
            reference_params=reference_params,
        )

    def shift_of(self, decision, kl_config=None):
        """``(KL(P_reference || P_policy), agreement)`` of a decision made with ``reference_params``."""
        kl = self.config.kl if kl_config is None else kl_config
        return shift.policy_shift(
            decision.reference_scores, decision.scores, decision.admissible, kl.mode, kl.floor, kl.temperature
        )

    def loss(self, net_params, state, mask, value):
        predicted = self.network.apply(net_params, state, mask)
        return jnp.mean((predicted - value) ** 2)

    def shard_envs(self, keys):
        """Spread a batch of per-episode keys (or any array whose leading axis is the envs) over the mesh (a no-op
        on one device).

        Episodes are independent, so XLA partitions the whole rollout along that axis; the replay
        memory and the updates stay replicated, so results match a single device.
        """
        if self.mesh is None or keys.ndim == 0 or keys.shape[0] % self.mesh.size:
            return keys
        sharding = jax.sharding.NamedSharding(self.mesh, jax.sharding.PartitionSpec("envs"))
        return jax.lax.with_sharding_constraint(keys, sharding)

    def _greedy_trajectories(self, net_params, keys, env_params=None, reference_params=None):
        keys = self.shard_envs(keys)
        env_params = self.env_params if env_params is None else env_params

        def policy(key, state, _):
            decision = self.decide(net_params, state, env_params=env_params, reference_params=reference_params)
            return (
                decision.action,
                jnp.bool_(False),
                _no_shift() if reference_params is None else self.shift_of(decision),
            )

        return rollout.collect(self.env, env_params, policy, self.featurize, keys, self.num_steps)

    def _demo_trajectories(self, keys):
        keys = self.shard_envs(keys)
        cfg = self.config.imitation

        def policy(key, state, _):
            obs = self.env.observe(state)
            if cfg.demonstrator == "orca":
                action = orca_robot_action(obs, self.env_params, safety_space=cfg.safety_space)
            else:
                action = moving_goal_dwa(
                    self.planner,
                    self.plan_params,
                    self.env,
                    state,
                    obs,
                    self.env_params,
                    self.state_clutter(state, self.env_params),
                ).action
            return action, jnp.bool_(False), _no_shift()

        return rollout.collect(self.env, self.env_params, policy, self.featurize, keys, self.num_steps)

    def _insert_returns(self, memory, trajectory, valid_episodes):
        returns = rollout.discounted_returns(trajectory.reward, trajectory.active, self.gamma_bar)
        valid = trajectory.active & rollout.stored_episodes(trajectory)[None] & valid_episodes[None]
        return self._insert_flat(memory, trajectory, returns, valid)

    @staticmethod
    def _insert_flat(memory, trajectory, values, valid):
        flat = lambda a: a.reshape((-1,) + a.shape[2:])  # noqa: E731
        return replay.insert(memory, flat(trajectory.state), flat(trajectory.mask), flat(values), flat(valid))

    def epsilon(self, episode):
        rl = self.config.rl
        slope = (rl.epsilon_end - rl.epsilon_start) / rl.epsilon_decay
        return jnp.where(episode < rl.epsilon_decay, rl.epsilon_start + slope * episode, rl.epsilon_end)

    def checkpoint_template(self):
        """The abstract training state (shapes, dtypes, and this process's default device) of this config, the
        target :func:`training.checkpoint.restore` fills: traced, never computed or compiled (a jitted build took
        ~5 s per run on the CPU, most of it compiling, and every evaluation of a run paid it). The device is
        explicit: without one orbax restores onto the devices the checkpoint was saved from and refuses a
        checkpoint written on the CPU when it is read on a GPU ("topology mismatch")."""
        shapes = jax.eval_shape(
            lambda key: self.init_train_state(self.init_net_params(key), self.empty_memory()), jax.random.key(0)
        )
        device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=device), shapes)

    def empty_memory(self):
        num_humans, num_features = self.observation_shape()
        return replay.init_memory(self.config.rl.capacity, num_humans, num_features)

    def observation_shape(self) -> tuple[int, int]:
        """``(entities, features)`` of :meth:`featurize`'s output, from the network's input on placeholder agents
        (the site observes its workers then its clutter entities, CrowdNav its humans): no env reset is
        traced, which on the site generates a layout (seconds, and every loaded run paid it)."""
        env = self.env
        count = env.max_workers + env.num_clutter_entities if self.site else env.max_humans
        robot = make_robot((0.0, 0.0), (1.0, 0.0))
        agents = ObservableAgents(
            position=jnp.zeros((count, 2)),
            velocity=jnp.zeros((count, 2)),
            radius=jnp.ones((count,)),
            mask=jnp.zeros((count,), bool),
        )
        probe = jax.eval_shape(
            lambda: value_networks.network_input(self.network, robot, agents, self.planner.feature_kinematics)
        )
        return tuple(probe[0].shape)

    # ------------------------------------------------------------------ imitation learning

    def imitation(self, progress=None, init_net_params=None, seed: int | None = None):
        """Collect demonstrations and fit the value network to their returns. Returns (params, memory, stats).

        ``init_net_params`` starts the fit (or, without demonstrations, the run) from a given model; ``seed``
        (default the config's) draws the demonstrations, the initial network and the minibatches, so one
        trainer serves the runs of several seeds with the same compiled programs."""
        cfg = self.config.imitation
        seed = self.config.seed if seed is None else int(seed)
        memory = self.empty_memory()
        outcomes = []
        chunk = cfg.parallel_envs
        for start in range(0, cfg.episodes, chunk):
            count = min(chunk, cfg.episodes - start)
            keys = episode_keys(seed, "train", chunk, start=start)  # fixed shape; extra episodes ignored
            valid = jnp.arange(chunk) < count
            trajectory = self._collect_demos(keys)
            memory = self._insert(memory, trajectory, valid)
            outcomes.append(np.asarray(rollout.episode_end(trajectory)[1])[:count])
        outcomes = np.concatenate(outcomes) if outcomes else np.zeros(0, int)
        net_params = (
            self.init_net_params(jax.random.fold_in(jax.random.key(seed), 7))
            if init_net_params is None
            else init_net_params
        )
        size = int(memory.size)
        stats = {
            "demonstrations": int(cfg.episodes),
            "demo_success": float(np.mean(outcomes == 3)) if len(outcomes) else 0.0,
            "demo_collision": float(np.mean(outcomes == 2)) if len(outcomes) else 0.0,
            "stored_transitions": size,
        }
        num_batches = size // cfg.batch_size
        if num_batches == 0 or cfg.epochs == 0:
            stats["il_loss"] = float("nan")
            return net_params, memory, stats
        epoch = self._epoch_programs.get(num_batches)
        if epoch is None:
            epoch = jax.jit(lambda p, o, m, k: self._fit_epoch(p, o, m, k, num_batches))
            self._epoch_programs[num_batches] = epoch
        opt_state = self.il_optimizer.init(net_params)
        key = jax.random.fold_in(jax.random.key(seed), 11)
        task = progress.add_task("imitation epochs", total=cfg.epochs) if progress else None
        previous = None
        for index in range(cfg.epochs):
            net_params, opt_state, loss = epoch(net_params, opt_state, memory, jax.random.fold_in(key, index))
            if previous is not None:  # one epoch behind: the next epoch is already queued when the host waits
                self._require_finite_il_loss(*previous)
            previous = (index, loss)
            if progress:
                progress.update(task, advance=1, description=f"imitation epochs (loss {float(loss):.4f})")
        self._require_finite_il_loss(*previous)
        checkpoint.require_finite(net_params, "imitation learning: the network parameters after the last epoch")
        stats["il_loss"] = float(loss)
        return net_params, memory, stats

    def _require_finite_il_loss(self, index: int, loss) -> None:
        cfg = self.config.imitation
        if not np.isfinite(float(loss)):
            raise checkpoint.NonFiniteError(
                f"imitation learning diverged at epoch {index + 1} of {cfg.epochs}: the mean loss is {float(loss)}; "
                f"lower imitation.learning_rate (now {cfg.learning_rate})"
            )

    def _fit_epoch(self, net_params, opt_state, memory, key, num_batches: int):
        batches = replay.epoch_batches(memory, key, self.config.imitation.batch_size, num_batches)

        def update(carry, index):
            params, opt = carry
            loss, grads = jax.value_and_grad(self.loss)(
                params, memory.state[index], memory.mask[index], memory.value[index]
            )
            updates, opt = self.il_optimizer.update(grads, opt, params)
            return (optax.apply_updates(params, updates), opt), loss

        (net_params, opt_state), losses = jax.lax.scan(update, (net_params, opt_state), batches)
        return net_params, opt_state, jnp.mean(losses)

    # ------------------------------------------------------------------ deep V-learning

    def init_train_state(self, net_params, memory, hyper: RunHyper | None = None) -> TrainState:
        """The state before the first RL iteration; the parallel learner's environments start the run's first
        ``parallel_envs`` train episodes (``hyper``: the run's seed and env overrides, default the config's)."""
        envs = None
        if self.config.rl.algorithm == "parallel":
            hyper = self.default_hyper() if hyper is None else hyper
            first = jnp.arange(self.config.rl.parallel_envs, dtype=jnp.int32)
            envs = rollout.start_envs(self.env, self.run_params(hyper), self._reset_keys(hyper), first)
        return TrainState(
            net_params=net_params,
            target_params=net_params,
            opt_state=self.rl_optimizer.init(net_params),
            memory=memory,
            episodes=jnp.int32(0),
            iteration=jnp.int32(0),
            env_steps=jnp.int32(0),
            envs=envs,
        )

    def _reset_keys(self, hyper: RunHyper):
        """``episodes (E,) -> (E,)`` reset keys of train episodes: RL continues the train stream after imitation."""
        offset = self.config.imitation.episodes
        return lambda episodes: jax.vmap(lambda k: jax.random.split(k)[0])(_train_keys(hyper.seed, episodes + offset))

    def rl_iteration(self, ts: TrainState, reference_params=None, hyper: RunHyper | None = None):
        """One jitted iteration: play (``episodic``: ``parallel_envs`` episodes; ``parallel``: ``rollout_steps``
        steps of the running envs), store TD targets, take the updates.

        With ``reference_params`` (a curriculum stage's frozen starting model) every visited state also
        yields ``KL(P_reference || P)`` over the admissible candidates (:mod:`training.shift`), and the
        learning reward is ``r - hyper.kl_weight * KL``.
        """
        if self.config.rl.algorithm == "parallel":
            return self.parallel_iteration(ts, reference_params, hyper)
        cfg = self.config.rl
        hyper = self.default_hyper() if hyper is None else hyper
        env_params = self.run_params(hyper)
        gamma_bar = discount(self.plan_params, env_params)
        count = cfg.parallel_envs
        # exploration draws come from each episode's own key; minibatch sampling from the iteration's
        key_update = jax.random.fold_in(jax.random.fold_in(jax.random.key(hyper.seed), 13), ts.iteration)
        episode_index = ts.episodes + jnp.arange(count, dtype=jnp.int32)
        # RL continues the train seed stream after the imitation episodes
        keys = self.shard_envs(_train_keys(hyper.seed, episode_index + self.config.imitation.episodes))
        epsilon = self.epsilon(episode_index)

        policy = self._exploring_policy(ts.net_params, env_params, reference_params, lambda eps: eps)
        trajectory = rollout.collect(self.env, env_params, policy, self.featurize, keys, self.num_steps, epsilon)
        reward = trajectory.reward - hyper.kl_weight * trajectory.shift_kl
        next_states = jnp.concatenate([trajectory.state[1:], trajectory.state[-1:]])
        next_masks = jnp.concatenate([trajectory.mask[1:], trajectory.mask[-1:]])
        next_value = self.network.apply(ts.target_params, next_states, next_masks)
        targets = rollout.td_targets(reward, trajectory.active, next_value, gamma_bar)
        valid = trajectory.active & rollout.stored_episodes(trajectory)[None]
        memory = self._insert_flat(ts.memory, trajectory, targets, valid)
        net_params, opt_state, losses = self._updates(ts, memory, key_update, hyper)
        refresh = (ts.iteration % self.target_every) == 0
        target_params = jax.tree.map(lambda new, old: jnp.where(refresh, new, old), net_params, ts.target_params)
        last, outcome = rollout.episode_end(trajectory)
        end_time = jnp.take_along_axis(trajectory.time, last[None], axis=0)[0]
        success = outcome == 3
        steps = jnp.maximum(jnp.sum(trajectory.active), 1)
        metrics = {
            "loss": jnp.mean(losses) if cfg.updates_per_iteration else jnp.float32(jnp.nan),
            "epsilon": jnp.mean(epsilon),
            "train_success": jnp.mean(success),
            "train_collision": jnp.mean(outcome == 2),
            "train_timeout": jnp.mean(outcome == 4),
            "train_nav_time": jnp.sum(jnp.where(success, end_time, 0.0)) / jnp.maximum(jnp.sum(success), 1),
            "memory_size": memory.size,
            "explored_fraction": jnp.sum(trajectory.explored) / steps,
        }
        if self.site:
            metrics["train_clutter_collision"] = jnp.mean(outcome == 5)
            metrics["train_task_failure"] = jnp.mean(outcome == 6)
        if reference_params is not None:
            metrics["shift_kl"] = jnp.sum(trajectory.shift_kl) / steps
            metrics["agreement"] = jnp.sum(trajectory.agreement) / steps
        new_state = TrainState(
            net_params=net_params,
            target_params=target_params,
            opt_state=opt_state,
            memory=memory,
            episodes=ts.episodes + count,
            iteration=ts.iteration + 1,
            env_steps=ts.env_steps + jnp.sum(trajectory.active, dtype=jnp.int32),
            envs=None,
        )
        return new_state, metrics

    def _exploring_policy(self, net_params, env_params, reference_params, epsilon_of):
        """The rollouts' per-env policy ``(key, state, arg) -> (action, explored, (shift_kl, agreement))``: the
        epsilon-greedy lookahead with epsilon ``epsilon_of(arg)``, and the policy shift from ``reference_params``."""

        def policy(step_key, state, arg):
            decision = self.decide(
                net_params,
                state,
                key=step_key,
                epsilon=epsilon_of(arg),
                env_params=env_params,
                reference_params=reference_params,
            )
            shift_record = _no_shift() if reference_params is None else self.shift_of(decision)
            return decision.action, decision.explored, shift_record

        return policy

    def _updates(self, ts: TrainState, memory, key, hyper: RunHyper):
        """``updates_per_iteration`` minibatch steps on uniform samples of ``memory``: (params, opt state, losses)."""
        cfg = self.config.rl

        def update(carry, update_key):
            params, opt = carry
            state, mask, value = replay.sample(memory, update_key, cfg.batch_size)
            loss, grads = jax.value_and_grad(self.loss)(params, state, mask, value)
            updates, opt = self.rl_optimizer.update(grads, opt, params)
            updates = jax.tree.map(lambda u: hyper.learning_rate * u, updates)
            return (optax.apply_updates(params, updates), opt), loss

        (net_params, opt_state), losses = jax.lax.scan(
            update, (ts.net_params, ts.opt_state), jax.random.split(key, cfg.updates_per_iteration)
        )
        return net_params, opt_state, losses

    def parallel_iteration(self, ts: TrainState, reference_params=None, hyper: RunHyper | None = None):
        """The parallel learner's iteration (``rl.algorithm: parallel``, module docstring): ``rollout_steps``
        steps of the running envs, their TD(lambda) targets into the memory, then the updates."""
        cfg = self.config.rl
        hyper = self.default_hyper() if hyper is None else hyper
        env_params = self.run_params(hyper)
        gamma_bar = discount(self.plan_params, env_params)
        key = jax.random.fold_in(jax.random.fold_in(jax.random.key(hyper.seed), 17), ts.iteration)
        key_collect, key_update = jax.random.split(key)

        policy = self._exploring_policy(ts.net_params, env_params, reference_params, self.epsilon)

        def bootstrap(inputs, masks):
            return self.network.apply(ts.net_params, inputs, masks)

        envs, segment = rollout.collect_segment(
            self.env,
            env_params,
            policy,
            self.featurize,
            bootstrap,
            jax.tree.map(self.shard_envs, ts.envs),
            key_collect,
            cfg.rollout_steps,
            self._reset_keys(hyper),
        )
        reward = segment.reward - hyper.kl_weight * segment.shift_kl
        targets = rollout.lambda_returns(
            reward, segment.terminated, segment.done, segment.next_value, gamma_bar, cfg.td_lambda
        )
        memory = self._insert_flat(ts.memory, segment, targets, jnp.ones_like(segment.done))
        net_params, opt_state, losses = self._updates(ts, memory, key_update, hyper)
        finished = segment.done
        ended = jnp.maximum(jnp.sum(finished), 1)
        rate = lambda code: jnp.sum(finished & (segment.outcome == code)) / ended  # noqa: E731
        success = finished & (segment.outcome == 3)
        steps = segment.done.size
        metrics = {
            "loss": jnp.mean(losses) if cfg.updates_per_iteration else jnp.float32(jnp.nan),
            "epsilon": jnp.mean(self.epsilon(envs.episode)),
            "episodes_ended": jnp.sum(finished),
            "train_success": rate(3),
            "train_collision": rate(2),
            "train_timeout": rate(4),
            "train_nav_time": jnp.sum(jnp.where(success, segment.time, 0.0)) / jnp.maximum(jnp.sum(success), 1),
            "memory_size": memory.size,
            "explored_fraction": jnp.mean(segment.explored),
        }
        if self.site:
            metrics["train_clutter_collision"] = rate(5)
            metrics["train_task_failure"] = rate(6)
        if reference_params is not None:
            metrics["shift_kl"] = jnp.mean(segment.shift_kl)
            metrics["agreement"] = jnp.mean(segment.agreement)
        new_state = TrainState(
            net_params=net_params,
            target_params=net_params,
            opt_state=opt_state,
            memory=memory,
            episodes=ts.episodes + jnp.sum(finished, dtype=jnp.int32),
            iteration=ts.iteration + 1,
            env_steps=ts.env_steps + jnp.int32(steps),
            envs=envs,
        )
        return new_state, metrics

    # ------------------------------------------------------------------ evaluation

    def _greedy_logs(self, net_params, phase, episodes, seed, chunk, hyper=None, reference_params=None):
        if phase == "train":
            raise ValueError("evaluation runs on val or test seeds, never on train seeds")
        env_params = self.run_params(hyper, phase)
        logs, shifts = [], []
        for start in range(0, episodes, chunk):
            count = min(chunk, episodes - start)
            trajectory = self._collect_greedy(
                net_params, episode_keys(seed, phase, count, start=start), env_params, reference_params
            )
            logs.append(rollout.episode_log(trajectory, self.gamma_bar))
            shifts.append((trajectory.shift_kl, trajectory.agreement, trajectory.active))
        log = jax.tree.map(lambda *parts: np.concatenate([np.asarray(p) for p in parts]), *logs)
        return log, env_params, shifts

    def evaluate(
        self,
        net_params,
        phase: str = "test",
        episodes: int | None = None,
        seed: int | None = None,
        chunk: int = 500,
        hyper: RunHyper | None = None,
    ) -> dict:
        """Greedy episodes on ``phase`` seeds (never the train stream); CrowdNav explorer statistics
        (plus the site's outcomes on the site)."""
        episodes = self.config.eval.test_episodes if episodes is None else int(episodes)
        seed = self.config.seed if seed is None else int(seed)
        log, env_params, _ = self._greedy_logs(net_params, phase, episodes, seed, chunk, hyper)
        return site_summary(log, env_params) if self.site else crowdnav_summary(log, env_params)

    def policy_shift(
        self,
        net_params,
        reference_params,
        phase: str = "val",
        episodes: int | None = None,
        seed: int | None = None,
        chunk: int = 500,
        hyper: RunHyper | None = None,
    ) -> dict:
        """How far ``net_params`` moved from ``reference_params``: the mean ``KL(P_reference || P)`` and
        argmax agreement over the states visited by greedy ``net_params`` episodes on ``phase`` seeds."""
        episodes = self.config.eval.val_episodes if episodes is None else int(episodes)
        seed = self.config.seed if seed is None else int(seed)
        _, _, shifts = self._greedy_logs(net_params, phase, episodes, seed, chunk, hyper, reference_params)
        kl = sum(float(np.sum(np.asarray(k))) for k, _, _ in shifts)
        agree = sum(float(np.sum(np.asarray(a))) for _, a, _ in shifts)
        steps = max(sum(int(np.sum(np.asarray(act))) for _, _, act in shifts), 1)
        return {"shift_kl": kl / steps, "agreement": agree / steps, "states": steps}


def _no_shift():
    return jnp.float32(0.0), jnp.bool_(True)


def _env_mesh(config):
    """A 1-D device mesh named ``envs`` over ``config.devices`` local devices (None for one device)."""
    available = jax.local_devices()
    count = len(available) if config.devices == 0 else config.devices
    if count > len(available):
        raise ValueError(f"devices={config.devices} but only {len(available)} local device(s) are visible")
    if count == 1:
        return None
    for path in ("rl.parallel_envs", "imitation.parallel_envs"):
        value = OmegaConf.select(config, path)
        if value % count:
            raise ValueError(f"{path}={value} must be a multiple of the {count} devices")
    return jax.sharding.Mesh(np.array(available[:count]), ("envs",))


def _train_keys(seed, index):
    """Keys of train-phase episodes ``index`` (same stream as :func:`jaxnav.seeding.episode_keys`);
    ``seed`` may be traced."""
    stream = jax.random.fold_in(jax.random.key(seed), PHASES["train"])
    return jax.vmap(lambda i: jax.random.fold_in(stream, i.astype(jnp.uint32)))(index)
