"""PPO baseline: Brax's ``ppo.train`` on the site (or CrowdNav) through :mod:`envs.brax_adapter`.

A continuous-action (``tanh_normal``) policy over the adapter's flat observation, next to the DWA and
SARL planners. ``ppo.train`` is called with :func:`envs.brax_adapter.wrap_for_training` as its
``wrap_env_fn``, so finished episodes restart on a freshly drawn scenario (layout from the pool,
task, workers, start) instead of Brax's replay of the first state.

Run: ``python -m training.ppo --config configs/ppo_site.yaml --out runs/ppo_site [key=value ...]``
(dot-list overrides, e.g. ``ppo.num_timesteps=1_000_000``). Writes ``config.yaml``,
``ppo_params.pkl`` (Brax's ``model.save_params``: normaliser, policy and value params),
``metrics.jsonl`` (one line per evaluation) and ``results.json``. :func:`load_policy` rebuilds the
policy for the evaluation suite: ``policy(key, state, obs, params) -> (command, brake_only)``.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from omegaconf import OmegaConf

from envs import brax_adapter as ba
from envs import crowdnav, site
from training import checkpoint, strict_json

DEFAULTS = {
    "env": {
        "scenario": "site",
        "max_workers": 4,
        "num_workers": 3,
        "num_clutter_entities": 8,
        "sensing": True,
        "pool_size": 64,
        "time_limit": 60.0,
        "progress_reward": 0.1,
        "tasks": list(site.TASKS),
        "local_goal_lookahead": 3.0,
    },
    "ppo": {
        "num_timesteps": 50_000_000,
        "num_envs": 2048,
        "episode_length": 237,
        "unroll_length": 20,
        "batch_size": 1024,
        "num_minibatches": 16,
        "num_updates_per_batch": 4,
        "learning_rate": 3e-4,
        "entropy_cost": 1e-3,
        "discounting": 0.99,
        "gae_lambda": 0.95,
        "clipping_epsilon": 0.2,
        "max_grad_norm": 1.0,
        "normalize_observations": True,
        "reward_scaling": 1.0,
        "num_evals": 10,
        "num_eval_envs": 256,
        "policy_hidden": [256, 256],
        "value_hidden": [256, 256],
    },
    "seed": 0,
}


def load_config(path: str | None = None, overrides: list[str] | None = None):
    """Defaults, then the YAML, then dot-list overrides; an unknown key is an error naming it."""
    config = OmegaConf.create(DEFAULTS)
    OmegaConf.set_struct(config, True)
    try:
        if path:
            config = OmegaConf.merge(config, OmegaConf.load(path))
        if overrides:
            config = OmegaConf.merge(config, OmegaConf.from_dotlist(list(overrides)))
    except Exception as error:  # omegaconf raises its own ConfigKeyError / ValidationError
        raise ValueError(f"bad PPO config: {error}") from None
    if config.env.scenario not in ("site", "crowdnav"):
        raise ValueError(f"env.scenario must be site or crowdnav, got {config.env.scenario!r}")
    return config


def make_env(config, key=None):
    """``(BraxNavEnv, env, params)`` from a config (a site draws its layout pool here: ~0.5 s per layout on a CPU)."""
    e = config.env
    if e.scenario == "crowdnav":
        env = crowdnav.CrowdNavEnv(max_humans=int(e.max_workers), kinematics_model="unicycle")
        params = env.make_params(num_humans=int(e.num_workers), time_limit=float(e.time_limit))
    else:
        env = site.SiteEnv(
            max_workers=int(e.max_workers),
            num_clutter_entities=int(e.num_clutter_entities),
            sensing_on=bool(e.sensing),
            tasks=tuple(e.tasks),
        )
        params = env.make_params(
            workers=dict(num_workers=int(e.num_workers)),
            time_limit=float(e.time_limit),
            local_goal_lookahead=float(e.local_goal_lookahead),
        )
        key = jax.random.PRNGKey(int(config.seed) + 10_000) if key is None else key
        params = env.with_layout_pool(params, key, int(e.pool_size))
    return ba.BraxNavEnv(env, params, progress_reward=float(e.progress_reward)), env, params


@contextlib.contextmanager
def _device_put_replicated_shim():
    """Brax 0.14's ``ppo.train`` calls ``jax.device_put_replicated``, which jax 0.10 removed. For the duration of
    the call only, provide the documented drop-in (``jax.device_put`` of a per-device stack onto a mesh of the
    devices); nothing is changed when jax still has it."""
    if "device_put_replicated" in vars(jax):
        yield
        return
    try:
        jax.device_put_replicated  # noqa: B018  (older jax: still there, behind a deprecation warning)
        yield
        return
    except AttributeError:
        pass

    def device_put_replicated(x, devices):
        # through an identity pmap, so the copies carry exactly the sharding of Brax's pmapped outputs: a
        # sharding of our own (a mesh axis of another name) made the jitted evaluator compile again at every
        # evaluation, as the donated eval state's leaves drifted from one sharding to the other
        devices = list(devices)
        stacked = jax.tree.map(lambda a: jnp.stack([jnp.asarray(a)] * len(devices)), x)
        return jax.pmap(lambda tree: tree, axis_name=axis, devices=devices)(stacked)

    from brax.training.agents.ppo import train as ppo_train

    axis = getattr(ppo_train, "_PMAP_AXIS_NAME", "i")  # the axis Brax pmaps its training epochs over

    jax.device_put_replicated = device_put_replicated
    try:
        yield
    finally:
        del jax.device_put_replicated


def _network_factory(config):
    from brax.training.agents.ppo import networks as ppo_networks

    return functools.partial(
        ppo_networks.make_ppo_networks,
        policy_hidden_layer_sizes=tuple(int(n) for n in config.ppo.policy_hidden),
        value_hidden_layer_sizes=tuple(int(n) for n in config.ppo.value_hidden),
    )


def train(config, out_dir: str | None = None, brax_env=None, quiet: bool = False) -> dict:
    """Train PPO; returns ``{"params", "make_policy", "metrics", ...}`` and writes ``out_dir`` if given."""
    from brax.io import model as brax_model
    from brax.training.agents.ppo import train as ppo_train

    p = config.ppo
    brax_env = make_env(config)[0] if brax_env is None else brax_env
    limit = ba.episode_steps(brax_env.params)
    if int(p.episode_length) > limit:
        raise ValueError(f"ppo.episode_length {p.episode_length} exceeds the env's own timeout ({limit} steps)")
    out = Path(out_dir) if out_dir else None
    if out:
        out.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(config, out / "config.yaml")
    log = []
    start = time.perf_counter()

    def progress(step, metrics):
        row = {
            "step": int(step),
            "seconds": time.perf_counter() - start,
            **{k: float(v) for k, v in metrics.items() if jnp.ndim(v) == 0},
        }
        log.append(row)
        if out:
            with open(out / "metrics.jsonl", "a") as f:
                f.write(json.dumps(strict_json.entry(row), allow_nan=False) + "\n")
        if not quiet:
            keys = [k for k in ("eval/episode_reward", "eval/episode_success", "eval/episode_collision") if k in row]
            print(f"step {row['step']:>12,}  {row['seconds']:8.1f}s  " + "  ".join(f"{k}={row[k]:.3f}" for k in keys))
        require_finite_losses(row, config)

    def save_latest(step, make_policy, params):  # every evaluation: a run cut short still leaves its policy
        checkpoint.require_finite(params, f"PPO at env step {int(step):,}: the policy parameters")
        if out:
            brax_model.save_params(str(out / "ppo_params.pkl"), params)
            (out / "ppo_params_step.txt").write_text(f"{int(step)}\n")

    with _device_put_replicated_shim():
        make_policy, params, metrics = _train_call(ppo_train, brax_env, p, config, progress, save_latest)
    seconds = time.perf_counter() - start
    if out:
        brax_model.save_params(str(out / "ppo_params.pkl"), params)
        from jaxnav.provenance import provenance

        final = {k: float(v) for k, v in metrics.items() if jnp.ndim(v) == 0}
        (out / "results.json").write_text(
            strict_json.dumps(
                {
                    "wall_seconds_incl_compile": seconds,
                    "final_metrics": final,
                    "evaluations": log,
                    "observation_size": brax_env.observation_size,
                    "provenance": provenance(),
                },
                indent=2,
            )
        )
    return {"params": params, "make_policy": make_policy, "metrics": metrics, "log": log, "seconds": seconds}


def require_finite_losses(row: dict, config) -> None:
    """Stop a PPO run whose logged training losses are NaN or inf (:class:`training.checkpoint.NonFiniteError`,
    naming the env step and the learning rate), instead of training on to a policy of NaNs."""
    bad = sorted(k for k, v in row.items() if k.startswith("training/") and not np.isfinite(v))
    if bad:
        raise checkpoint.NonFiniteError(
            f"PPO diverged at env step {row['step']:,}: {', '.join(bad)} not finite; lower ppo.learning_rate "
            f"(now {config.ppo.learning_rate})"
        )


def _train_call(ppo_train, brax_env, p, config, progress, policy_params_fn=lambda *args: None):
    return ppo_train.train(
        environment=brax_env,
        num_timesteps=int(p.num_timesteps),
        num_envs=int(p.num_envs),
        episode_length=int(p.episode_length),
        wrap_env_fn=ba.wrap_for_training,
        unroll_length=int(p.unroll_length),
        batch_size=int(p.batch_size),
        num_minibatches=int(p.num_minibatches),
        num_updates_per_batch=int(p.num_updates_per_batch),
        learning_rate=float(p.learning_rate),
        entropy_cost=float(p.entropy_cost),
        discounting=float(p.discounting),
        gae_lambda=float(p.gae_lambda),
        clipping_epsilon=float(p.clipping_epsilon),
        max_grad_norm=float(p.max_grad_norm),
        normalize_observations=bool(p.normalize_observations),
        reward_scaling=float(p.reward_scaling),
        num_evals=int(p.num_evals),
        num_eval_envs=int(p.num_eval_envs),
        seed=int(config.seed),
        network_factory=_network_factory(config),
        progress_fn=progress,
        policy_params_fn=policy_params_fn,
    )


def make_policy_fn(brax_env: ba.BraxNavEnv, config, params, deterministic: bool = True):
    """``policy(key, state, obs, env_params) -> ((v, omega), brake_only=False)`` for the evaluation suite.

    ``obs`` / ``state`` are the wrapped env's own (not Brax's): the flat observation is rebuilt with the
    adapter's :meth:`~envs.brax_adapter.BraxNavEnv.observe` and the action scaled with ``env_params``'
    robot limits. ``deterministic`` takes the mode of the policy distribution.
    """
    from brax.training.acme import running_statistics
    from brax.training.agents.ppo import networks as ppo_networks

    preprocess = running_statistics.normalize if bool(config.ppo.normalize_observations) else (lambda x, y: x)
    networks = _network_factory(config)(
        brax_env.observation_size, brax_env.action_size, preprocess_observations_fn=preprocess
    )
    inference = ppo_networks.make_inference_fn(networks)((params[0], params[1]), deterministic=deterministic)
    # a policy trained on the task's goal (local_goal_lookahead 0) keeps seeing it, whatever the env shows
    task_goal = config.env.scenario == "site" and float(config.env.local_goal_lookahead) == 0.0

    def policy(key, state, obs, env_params):
        if task_goal:
            obs = obs._replace(robot=obs.robot.replace(goal=state.est_robot.goal))
        flat = brax_env.observe(obs, state)
        action, _ = inference(flat[None], key)
        return ba.action_to_command(action[0], env_params.robot_limits), jnp.bool_(False)

    return policy


def load_policy(run_dir, deterministic: bool = True, env=None):
    """``(policy, brax_env)`` from a run directory written by :func:`train` (see :func:`load_run`)."""
    brax_env, config, params = load_run(run_dir, env)
    return make_policy_fn(brax_env, config, params, deterministic), brax_env


def load_run(run_dir, env=None):
    """``(brax_env, config, params)`` of a run directory written by :func:`train`.

    ``env``: evaluate in this env (e.g. the lab's SiteEnv) instead of building the run's own (which draws
    its layout pool); its observation must have the size the policy was trained on, else ``ValueError``.
    """
    from brax.io import model as brax_model

    run = Path(run_dir)
    if not (run / "ppo_params.pkl").is_file():
        raise ValueError(f"{run} is not a PPO run: ppo_params.pkl is missing")
    if not (run / "config.yaml").is_file():
        raise ValueError(f"{run} is not a PPO run: config.yaml is missing")
    config = load_config(str(run / "config.yaml"))
    if env is None:
        brax_env = make_env(config)[0]
    else:
        params = env.make_params(time_limit=float(config.env.time_limit))
        brax_env = ba.BraxNavEnv(env, params)
    try:
        params = brax_model.load_params(str(run / "ppo_params.pkl"))
        trained_size = int(np.shape(params[0].mean)[-1])
    except Exception as error:  # a truncated or foreign pickle
        raise ValueError(f"{run / 'ppo_params.pkl'} is not a Brax PPO parameter file ({error})") from None
    if trained_size != brax_env.observation_size:
        raise ValueError(
            f"{run}: the policy was trained on {trained_size} observation features, this env gives "
            f"{brax_env.observation_size} (max_workers / num_clutter_entities / scenario differ)"
        )
    return brax_env, config, params


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.ppo", description=__doc__.splitlines()[0])
    parser.add_argument("overrides", nargs="*", help="dot-list overrides, e.g. ppo.num_timesteps=1000000")
    parser.add_argument("--config", default=str(Path(__file__).resolve().parents[1] / "configs" / "ppo_site.yaml"))
    parser.add_argument("--out", required=True, help="run directory")
    args = parser.parse_args(argv)
    try:
        config = load_config(args.config, args.overrides)
        result = train(config, args.out)
    except ValueError as error:
        print(f"ppo: error: {error}", file=sys.stderr)
        return 2
    print(f"done in {result['seconds']:.1f} s; params in {args.out}/ppo_params.pkl")
    return 0


if __name__ == "__main__":
    sys.exit(main())
