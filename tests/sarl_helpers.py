"""Inputs and error measure shared by the SARL kernel tests (test_fused_sarl, test_wgmma_sarl)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

WORKERS = 5


def random_sets(key, sets, workers=WORKERS, valid=0.7):
    """``(state (sets, workers, 13), mask (sets, workers))``: normal features, a ``valid`` fraction of workers, and
    the edge cases first: a set with no valid worker, one with all, one with only the last."""
    k_state, k_mask = jax.random.split(key)
    state = jax.random.normal(k_state, (sets, workers, 13))
    mask = jax.random.uniform(k_mask, (sets, workers)) < valid
    mask = mask.at[0].set(False).at[1].set(True).at[2].set(jnp.arange(workers) == workers - 1)
    return state, mask


def relative_error(a, b):
    return float(jnp.linalg.norm(a - b) / jnp.linalg.norm(b))
