"""Evaluate a scripted robot policy on CrowdNav test episodes from a config, with provenance."""

from __future__ import annotations

import time

import jax
from omegaconf import DictConfig, OmegaConf

from envs import policies
from envs.crowdnav import CrowdNavEnv
from envs.episodes import crowdnav_summary, run_episodes
from jaxnav.provenance import provenance
from jaxnav.seeding import episode_keys

POLICIES = ("orca", "linear", "random")


def make_env(config: DictConfig):
    env_cfg = config.env
    env = CrowdNavEnv(
        max_humans=int(env_cfg.max_workers), scenario=str(env_cfg.scenario), kinematics_model=str(env_cfg.kinematics)
    )
    params = env.make_params(**OmegaConf.to_container(env_cfg.params, resolve=True))
    return env, params


def make_policy(name: str):
    if name == "orca":
        return lambda key, obs, params: policies.orca_robot_action(obs, params, safety_space=0.0)
    if name == "linear":
        return lambda key, obs, params: policies.linear_action(obs, params)
    if name == "random":
        return policies.random_holonomic_action
    raise ValueError(f"unknown policy {name!r}; choose one of {POLICIES}")


def evaluate_policy(config: DictConfig, policy_name: str, episodes: int | None = None, seed: int | None = None):
    """Roll ``episodes`` test episodes (seeds of the ``test`` phase only) and summarise them."""
    env, params = make_env(config)
    if env.kinematics_model != "holonomic":
        raise ValueError("the scripted CrowdNav policies are holonomic; set env.kinematics=holonomic")
    episodes = int(config.envs.episodes if episodes is None else episodes)
    seed = int(config.eval.seed if seed is None else seed)
    if episodes <= 0:
        raise ValueError(f"episodes must be > 0, got {episodes}")
    policy = make_policy(policy_name)
    run = jax.jit(lambda keys: run_episodes(env, policy, params, keys))
    start = time.perf_counter()
    log = jax.block_until_ready(run(episode_keys(seed, "test", episodes)))
    wall = time.perf_counter() - start
    summary = crowdnav_summary(log, params)
    return {
        "policy": policy_name,
        "seed": seed,
        "phase": "test",
        "wall_seconds_incl_compile": wall,
        "summary": summary,
        "config": OmegaConf.to_container(config, resolve=True),
        "provenance": provenance(),
    }
