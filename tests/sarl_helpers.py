"""Inputs and error measure shared by the SARL value backend tests (test_wgmma_sarl, test_value_backends)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxnav.types import ObservableAgents, RobotState

WORKERS = 5


def random_sets(key, sets, workers=WORKERS, valid=0.7):
    """``(state (sets, workers, 13), mask (sets, workers))``: normal features, a ``valid`` fraction of workers, and
    the edge cases first: a set with no valid worker, one with all, one with only the last."""
    k_state, k_mask = jax.random.split(key)
    state = jax.random.normal(k_state, (sets, workers, 13))
    mask = jax.random.uniform(k_mask, (sets, workers)) < valid
    mask = mask.at[0].set(False).at[1].set(True).at[2].set(jnp.arange(workers) == workers - 1)
    return state, mask


def random_agents(key, sets, workers=WORKERS, valid=0.8):
    """``sets`` robots (``RobotState``, fields ``(sets, ...)``) and ``workers`` workers each (``ObservableAgents``,
    ``(sets, workers, ...)``) in a 10 m square, a ``valid`` fraction of the workers real; the first set has none."""
    keys = jax.random.split(key, 7)
    u = lambda k, shape, lo, hi: jax.random.uniform(k, shape, minval=lo, maxval=hi)  # noqa: E731
    robot = RobotState(
        position=u(keys[0], (sets, 2), -5, 5),
        velocity=u(keys[1], (sets, 2), -1, 1),
        heading=u(keys[2], (sets,), -3, 3),
        speed=jnp.zeros(sets),
        omega=jnp.zeros(sets),
        goal=u(keys[3], (sets, 2), -5, 5),
        radius=jnp.full(sets, 0.3),
        v_pref=jnp.ones(sets),
    )
    mask = (jax.random.uniform(keys[6], (sets, workers)) < valid).at[0].set(False)
    humans = ObservableAgents(
        position=u(keys[4], (sets, workers, 2), -5, 5),
        velocity=u(keys[5], (sets, workers, 2), -1, 1),
        radius=jnp.full((sets, workers), 0.3),
        mask=mask,
    )
    return robot, humans


def relative_error(a, b):
    return float(jnp.linalg.norm(a - b) / jnp.linalg.norm(b))
