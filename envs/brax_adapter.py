"""Our environments behind Brax's ``Env`` API, for Brax's trainers (PPO) and wrappers.

:class:`BraxNavEnv` wraps a :class:`envs.site.SiteEnv` or a unicycle :class:`envs.crowdnav.CrowdNavEnv`
with fixed params: ``reset(rng) -> State``, ``step(state, action) -> State``, ``observation_size``,
``action_size``, ``backend`` (``"jaxnav"``). ``state.pipeline_state`` is our env state (a pytree;
Brax's wrappers only ``tree.map`` over it).

**Action.** ``a in [-1, 1]^2`` (clipped) scaled to the robot's limits:
``v = v0 + (a0 + 1) / 2 * (max_speed - v0)`` with ``v0 = max(min_speed, 0)`` (forward only, as the baseline was
built: the Husky's reverse is left to the lattice planners), ``omega = a1 * max_omega`` (Husky: v in
[0, 1] m/s, omega in [-1, 1] rad/s); the env then clips the command to its dynamic window (acceleration
limits) as for every other policy (:func:`action_to_command`).

**Observation** (:func:`flat_observation`, size ``ROBOT_FEATURES [+ 4 site] + N * WORKER_FEATURES
[+ K * ENTITY_FEATURES]``): everything in the robot frame (the rotation that CrowdNav's value
networks use), padded slots zero with a 0 mask feature:
robot ``[goal_x, goal_y, goal_distance, speed, omega, v_pref, radius]`` (on the site the goal is the
observation's, i.e. the global plan's local goal, :meth:`envs.site.SiteEnv.planner_goal`); site only: task one-hot
(send, summon, accompany) and elapsed time / time limit; per worker (observed, after sensing)
``[x, y, vx, vy, radius, surface gap, mask]``; per clutter entity ``[x, y, radius, surface gap, mask]``.

**Reward.** The env's own reward plus an optional potential-based progress term
``progress_reward * (d_goal(s) - d_goal(s'))`` (Ng et al. 1999: leaves the optimal policy unchanged,
but gives PPO a dense signal on a 45 x 35 m site). ``progress_reward = 0`` gives the env's reward.

**Done and metrics.** ``done = terminated | truncated`` of the env (collision, success, task failure,
timeout); ``info["truncation"]`` is 1 on the env's own timeout. ``state.metrics`` holds per-step outcome
indicators (``success``, ``collision`` (worker / human), ``clutter_collision``, ``accompany_failed``,
``timeout``) and ``min_gap`` (closest surface gap to a worker this step, capped at 10 m); Brax's
``EpisodeWrapper`` sums the indicators over an episode, so they are the episode's outcome.

**Auto-reset draws a fresh scenario.** Brax's ``AutoResetWrapper`` replaces a finished episode by the
*cached first state* of that env slot, so every slot would replay one scenario forever. Use
:func:`wrap_for_training` instead (it is the ``wrap_env_fn`` that :mod:`training.ppo` passes to
``brax.training.agents.ppo.train``): ``VmapWrapper -> EpisodeWrapper -> FreshAutoResetWrapper``, where
:class:`FreshAutoResetWrapper` keeps a per-slot key in ``info["reset_key"]``, and when an episode
ends calls ``env.reset`` with a new split of it (a new layout from the pool, task, workers, start), then
scatters it into the batch. Only the finished envs are reset (gathered ``ceil(batch / 32)`` at a time in
a ``while_loop``, :func:`envs.wrappers.reset_finished`, as :class:`envs.wrappers.VmapAutoReset` does),
not the whole batch every step: a site reset costs several steps.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
from brax.envs import base as brax_base
from brax.envs.wrappers import training as brax_training

from envs import crowdnav, site
from envs.wrappers import reset_finished
from jaxnav.types import ObservableAgents, RobotState

ROBOT_FEATURES = 7
SITE_EXTRA_FEATURES = 4  # task one-hot (3) + time fraction
WORKER_FEATURES = 7
ENTITY_FEATURES = 5
GAP_CAP = 10.0
METRIC_KEYS = ("success", "collision", "clutter_collision", "accompany_failed", "timeout", "min_gap")


def action_to_command(action, limits) -> jnp.ndarray:
    """``[-1, 1]^2`` (clipped) to ``(v, omega)`` within the static limits (see the module docstring)."""
    a = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
    forward = jnp.maximum(limits.min_speed, 0.0)  # forward only, as trained: the lattice planners reverse, PPO does not
    v = forward + 0.5 * (a[..., 0] + 1.0) * (limits.max_speed - forward)
    return jnp.stack([v, a[..., 1] * limits.max_omega], -1)


def _to_robot_frame(robot: RobotState, xy):
    c, s = jnp.cos(robot.heading), jnp.sin(robot.heading)
    return jnp.stack([c * xy[..., 0] + s * xy[..., 1], -s * xy[..., 0] + c * xy[..., 1]], -1)


def _agent_features(robot: RobotState, agents: ObservableAgents, with_velocity: bool):
    rel = _to_robot_frame(robot, agents.position - robot.position)
    gap = jnp.clip(
        jnp.linalg.norm(agents.position - robot.position, axis=-1) - agents.radius - robot.radius, -GAP_CAP, GAP_CAP
    )
    parts = [rel] + ([_to_robot_frame(robot, agents.velocity)] if with_velocity else [])
    parts += [agents.radius[:, None], gap[:, None], jnp.ones_like(gap)[:, None]]
    features = jnp.concatenate(parts, -1)
    return jnp.where(agents.mask[:, None], features, 0.0).reshape(-1)


def flat_observation(
    robot: RobotState, humans: ObservableAgents, entities: ObservableAgents | None = None, task=None, time_fraction=None
) -> jnp.ndarray:
    """The flat observation vector (layout in the module docstring). Pure, unbatched."""
    goal = _to_robot_frame(robot, robot.goal - robot.position)
    parts = [
        goal,
        jnp.linalg.norm(robot.goal - robot.position)[None],
        jnp.stack([robot.speed, robot.omega, robot.v_pref, robot.radius]).astype(jnp.float32),
    ]
    if task is not None:
        parts += [jax.nn.one_hot(task, len(site.TASKS)), jnp.reshape(time_fraction, (1,))]
    parts.append(_agent_features(robot, humans, True))
    if entities is not None:
        parts.append(_agent_features(robot, entities, False))
    return jnp.concatenate(parts).astype(jnp.float32)


class BraxNavEnv(brax_base.Env):
    """A :class:`~envs.site.SiteEnv` or unicycle :class:`~envs.crowdnav.CrowdNavEnv` as a ``brax.envs.Env``.

    Args:
      env: the environment (static structure).
      params: its params (fixed for the adapter; give a site a ``layout_pool`` so reset is cheap).
      progress_reward: weight of the potential-based progress term (per metre of goal distance gained).
    """

    def __init__(self, env, params, progress_reward: float = 0.0):
        if isinstance(env, site.SiteEnv):
            self._site = True
        elif isinstance(env, crowdnav.CrowdNavEnv):
            if env.kinematics_model != "unicycle":
                raise ValueError(
                    "the Brax adapter's action is (v, omega): build CrowdNavEnv(kinematics_model="
                    f"'unicycle'), got {env.kinematics_model!r}"
                )
            self._site = False
        else:
            raise TypeError(f"BraxNavEnv wraps a SiteEnv or a CrowdNavEnv, got {type(env).__name__}")
        if not float(progress_reward) >= 0:
            raise ValueError(f"progress_reward must be >= 0, got {progress_reward}")
        self.env, self.params, self.progress_reward = env, params, float(progress_reward)

    # ------------------------------------------------------------------ Brax API

    @property
    def observation_size(self) -> int:
        if self._site:
            return (
                ROBOT_FEATURES
                + SITE_EXTRA_FEATURES
                + self.env.max_workers * WORKER_FEATURES
                + self.env.num_clutter_entities * ENTITY_FEATURES
            )
        return ROBOT_FEATURES + self.env.max_humans * WORKER_FEATURES

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return "jaxnav"

    def reset(self, rng: jax.Array) -> brax_base.State:
        obs, state = self.env.reset(rng, self.params)
        zero = jnp.float32(0.0)
        metrics = {k: zero for k in METRIC_KEYS}
        metrics["min_gap"] = jnp.float32(GAP_CAP)
        return brax_base.State(
            pipeline_state=state,
            obs=self.observe(obs, state),
            reward=zero,
            done=zero,
            metrics=metrics,
            info={"truncation": zero},
        )

    def step(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
        prev = state.pipeline_state
        command = action_to_command(action, self.params.robot_limits)
        obs, nxt, reward, terminated, truncated, info = self.env.step(jax.random.PRNGKey(0), prev, command, self.params)
        progress = jnp.linalg.norm(prev.robot.goal - prev.robot.position) - jnp.linalg.norm(
            prev.robot.goal - nxt.robot.position
        )
        # accompany moves the goal (the follow point): no progress term for it
        if self._site:
            progress = jnp.where(prev.task == site.ACCOMPANY, 0.0, progress)
        reward = reward + self.progress_reward * progress
        code = info["outcome"]
        metrics = {  # keys other code added (Brax's trainers add "reward") are kept
            **state.metrics,
            "success": (code == crowdnav.REACH_GOAL).astype(jnp.float32),
            "collision": (code == crowdnav.COLLISION).astype(jnp.float32),
            "clutter_collision": (code == site.CLUTTER_COLLISION).astype(jnp.float32),
            "accompany_failed": (code == site.ACCOMPANY_FAILED).astype(jnp.float32),
            "timeout": (code == crowdnav.TIMEOUT).astype(jnp.float32),
            "min_gap": jnp.minimum(info["dmin"], GAP_CAP).astype(jnp.float32),
        }
        done = (terminated | truncated).astype(jnp.float32)
        state.info.update(truncation=truncated.astype(jnp.float32))
        return state.replace(
            pipeline_state=nxt,
            obs=self.observe(obs, nxt),
            reward=reward.astype(jnp.float32),
            done=done,
            metrics=metrics,
        )

    # ------------------------------------------------------------------ helpers

    def observe(self, obs, state) -> jnp.ndarray:
        """The flat observation of an env observation / state pair (also used by the PPO policy)."""
        if self._site:
            return flat_observation(
                obs.robot, obs.workers, obs.entities, state.task, state.time / self.params.time_limit
            )
        return flat_observation(obs.robot, obs.humans)

    def command(self, action) -> jnp.ndarray:
        """The ``(v, omega)`` command of an action in ``[-1, 1]^2``."""
        return action_to_command(action, self.params.robot_limits)


class FreshAutoResetWrapper(brax_training.Wrapper):
    """Auto-reset to a *freshly drawn* scenario (not the cached first state; see the module docstring)."""

    def reset(self, rng: jax.Array) -> brax_base.State:
        keys = jax.vmap(jax.random.split)(rng) if rng.ndim > 1 else jax.random.split(rng)
        state = self.env.reset(keys[..., 0, :])
        state.info["reset_key"] = keys[..., 1, :]
        return state

    def step(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
        if "steps" in state.info:
            state.info.update(steps=jnp.where(state.done, jnp.zeros_like(state.info["steps"]), state.info["steps"]))
        state = state.replace(done=jnp.zeros_like(state.done))
        state = self.env.step(state, action)
        done = state.done > 0
        if state.info["reset_key"].ndim == 1:  # one unbatched env: reset and select
            keys = jax.random.split(state.info["reset_key"])
            fresh = self.env.reset(keys[0])
            pick = lambda x, y: jnp.where(done, x, y)  # noqa: E731
            pipeline_state = jax.tree.map(pick, fresh.pipeline_state, state.pipeline_state)
            obs = pick(fresh.obs, state.obs)
            state.info["reset_key"] = jnp.where(done, keys[1], state.info["reset_key"])
            return state.replace(pipeline_state=pipeline_state, obs=obs)
        keys = jax.vmap(jax.random.split)(state.info["reset_key"])
        batch = done.shape[0]

        def reset_batch(reset_keys):
            fresh = self.env.reset(reset_keys)
            return fresh.pipeline_state, fresh.obs

        # only the finished envs are reset (compacted, ceil(batch / 32) per loop trip: envs.wrappers.reset_finished)
        pipeline_state, obs = reset_finished(
            reset_batch, keys[:, 0], done, (state.pipeline_state, state.obs), math.ceil(batch / 32)
        )
        state.info["reset_key"] = jnp.where(done[:, None], keys[:, 1], state.info["reset_key"])
        return state.replace(pipeline_state=pipeline_state, obs=obs)


def wrap_for_training(
    env: brax_base.Env, episode_length: int = 1000, action_repeat: int = 1, randomization_fn: Any = None
) -> brax_base.Env:
    """Brax's training wrapping with a fresh-scenario auto-reset (pass as ``ppo.train(wrap_env_fn=...)``)."""
    if randomization_fn is not None:
        raise ValueError(
            "domain randomisation goes through the env params (e.g. a layout pool), not Brax's randomization_fn"
        )
    env = brax_training.VmapWrapper(env)
    env = brax_training.EpisodeWrapper(env, episode_length, action_repeat)
    return FreshAutoResetWrapper(env)


def episode_steps(params) -> int:
    """Steps until the env's own timeout (``time >= time_limit - 1`` is checked at the start of a step)."""
    import math

    return int(math.ceil((float(params.time_limit) - 1.0) / float(params.time_step))) + 1
