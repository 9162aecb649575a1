"""The policy-shift penalty between curriculum stages (the paper's Eq. 3-5).

At a visited state the planner scores every admissible candidate ``a_i`` by its lookahead value
``s_i = R(s, a_i) + gamma_bar V(s'_i)``. The paper turns the scores into a Plackett-Luce
first-choice distribution ``P(a_i) = s_i / sum_j s_j`` over the admissible candidates and
penalises the learning reward by ``lambda * KL(P_old || P_new)``, ``P_old`` from the frozen model
that started the stage and ``P_new`` from the model being trained.

**Positive scores.** The Plackett-Luce formula needs ``s_i > 0``, but lookahead scores are negative
near a collision (CrowdNav's penalty is -0.25). Mode ``shift`` (default) uses
``w_i = s_i - min_j s_j + floor`` over the admissible set: the worst admissible candidate gets weight
``floor`` and the order of the scores is kept. Adding a constant to a model's values leaves its
distribution unchanged (only differences between candidates matter), and ``floor`` (in value units)
bounds how peaked the distribution can be: the best-to-worst ratio is ``(range + floor) / floor``.
Mode ``softmax`` uses ``P = softmax(s / temperature)`` instead (also shift-invariant).

States with fewer than two admissible candidates have no choice to shift: their KL is 0 and they
count as agreeing. Everything here is per state and jittable; vmap it over steps and episodes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

MODES = ("shift", "softmax")


def choice_distribution(scores, admissible, mode: str = "shift", floor=0.05, temperature=0.1):
    """Plackett-Luce first-choice probabilities ``(K,)`` over the admissible candidates (0 elsewhere)."""
    if mode not in MODES:
        raise ValueError(f"unknown KL mode {mode!r}; choose one of {MODES}")
    any_admissible = jnp.any(admissible)
    admissible = jnp.where(any_admissible, admissible, jnp.arange(scores.shape[-1]) == 0)  # the brake fallback
    if mode == "shift":
        lowest = jnp.min(jnp.where(admissible, scores, jnp.inf))
        weights = jnp.where(admissible, scores - lowest + floor, 0.0)
        return weights / jnp.sum(weights)
    logits = jnp.where(admissible, scores / temperature, -jnp.inf)
    return jax.nn.softmax(logits)


def kl_divergence(p_old, p_new):
    """``KL(P_old || P_new) = sum_i P_old(i) log(P_old(i) / P_new(i))`` (terms with ``P_old = 0`` are 0)."""
    tiny = jnp.finfo(jnp.float32).tiny  # a softmax can underflow to 0 where P_old is not
    positive = p_old > 0
    log_ratio = jnp.log(jnp.where(positive, p_old, 1.0)) - jnp.log(jnp.maximum(jnp.where(positive, p_new, 1.0), tiny))
    return jnp.maximum(jnp.sum(jnp.where(positive, p_old * log_ratio, 0.0)), 0.0)


def policy_shift(scores_old, scores_new, admissible, mode: str = "shift", floor=0.05, temperature=0.1):
    """``(KL(P_old || P_new), argmax agreement)`` at one state.

    Agreement compares the greedy picks (first maximum over the admissible set, as the planner
    chooses); states with fewer than two admissible candidates give ``(0, True)``.
    """
    choice = jnp.sum(admissible) >= 2
    p_old = choice_distribution(scores_old, admissible, mode, floor, temperature)
    p_new = choice_distribution(scores_new, admissible, mode, floor, temperature)
    pick_old = jnp.argmax(jnp.where(admissible, scores_old, -jnp.inf))
    pick_new = jnp.argmax(jnp.where(admissible, scores_new, -jnp.inf))
    kl = jnp.where(choice, kl_divergence(p_old, p_new), 0.0)
    return kl, ~choice | (pick_old == pick_new)
