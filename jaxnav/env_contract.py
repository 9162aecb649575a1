"""What the planner reads from an environment beyond the core interface, written as Protocols.

Every environment the planner drives (:meth:`jaxnav.planner.Planner.act`) provides ``observe(state)`` and, for
the privileged lookahead, ``lookahead(state, action, params)``, and its params carry CrowdNav's reward terms
(``time_step``, ``robot_v_pref``, ``robot_limits``, ``collision_penalty``, ``success_reward``,
``discomfort_dist``, ``discomfort_penalty_factor``). Two capabilities are optional, and the planner uses them
where an environment (or its params) has them:

* :class:`MovingGoalEnv`: the goal moves (the construction site's accompany task, where the goal is a follow
  point walking with its target). The planner then keeps its at-goal brake off while the goal moves and, in the
  constant-velocity lookahead, moves the next states' goal with it.
* :class:`DangerParams`: the reward charges dangerous approaches to workers (the site's ``danger_penalty``
  and the thresholds of :func:`jaxnav.danger.approach_cost`). The constant-velocity lookahead then charges
  them too, on the observed workers.

Both are ``runtime_checkable``: conformance is structural (``isinstance`` checks that the members exist), so
an environment declares nothing; :class:`envs.site.SiteEnv` and :class:`envs.site.SiteParams` conform,
CrowdNav's environment and params do not.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

from jaxnav.types import Array


@runtime_checkable
class MovingGoalEnv(Protocol):
    """An environment whose goal can move."""

    def goal_is_moving(self, state: Any) -> Array:
        """``True`` (traced bool) while the robot's goal moves: braking "at the goal" would let it run away."""
        ...

    def goal_velocity(self, state: Any) -> Array:
        """The velocity ``(2,)`` the robot's goal moves with; zero for a fixed goal."""
        ...


@runtime_checkable
class DangerParams(Protocol):
    """Env params whose reward charges dangerous approaches to workers (:func:`jaxnav.danger.approach_cost`).

    ``danger_penalty``: per second and m/s of approach above the limit (0: not charged); ``danger_range``: the
    gap (m) within which approaches count; ``danger_approach_speed`` / ``surprise_approach_speed``: the m/s
    allowed toward a worker who sees / does not see the robot; ``worker_fov_half_angle``: a worker's field of
    view either side of its facing (rad).
    """

    danger_penalty: Array
    danger_range: Array
    danger_approach_speed: Array
    surprise_approach_speed: Array
    worker_fov_half_angle: Array
