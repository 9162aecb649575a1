"""Scenarios as pure-functional environments (gymnax-style): CrowdNav crossing, wrappers, policies."""

from envs.crowdnav import CrowdNavEnv, CrowdNavParams, CrowdNavState, Observation  # noqa: F401
from envs.wrappers import AutoReset, EpisodeStats  # noqa: F401
