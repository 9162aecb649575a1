"""How the planner evaluates its value network: named value backends behind one small interface.

A backend turns ``(network, params, robot, humans)`` into the value ``V`` of that state. The planner
(:class:`jaxnav.planner.Planner`) holds one and knows nothing else about it: any layout, weight packing or
precompute a backend needs happens inside it.

* ``"xla"`` (default): the Flax module itself (:mod:`jaxnav.value_networks`), compiled by XLA. Runs on every
  device, computes every network, and is differentiable, so training uses it.
* ``"wgmma"``: SARL as Hopper kernels (Pallas Mosaic GPU, :mod:`jaxnav.value_backends.wgmma`). Inference only,
  bf16 products, SARL with the global state and no occupancy map only; off a GPU it runs in Pallas' GPU
  interpreter (slow, for tests).

Use :func:`get` to build one by name (with its options object, e.g. a
:class:`~jaxnav.value_backends.wgmma.WgmmaConfig`), and :func:`register` to add another.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

if TYPE_CHECKING:  # this module stays free of JAX, so that the command line lists the names without loading it
    from jaxnav.types import Array, ObservableAgents, RobotState


@runtime_checkable
class ValueBackend(Protocol):
    """What the planner needs from a value backend.

    ``name``: its registry name. ``differentiable``: whether gradients flow through :meth:`values` (a training
    loss needs that; inference-only kernels say ``False``).
    """

    name: str
    differentiable: bool

    def supports(self, network: Any) -> bool:
        """Whether this backend computes ``network`` (a module from :mod:`jaxnav.value_networks`)."""
        ...

    def values(self, network: Any, params: Any, robot: RobotState, humans: ObservableAgents, kinematics: str) -> Array:
        """``V`` of one state: unbatched ``robot``, ``humans`` ``(N, ...)``; vmappable over both.

        ``kinematics``: the feature kinematics (``holonomic`` or ``unicycle``, :func:`jaxnav.features.joint_state`).
        """
        ...


@dataclasses.dataclass(frozen=True)
class XlaBackend:
    """The Flax module as XLA compiles it: :func:`jaxnav.value_networks.network_input`, then ``network.apply``."""

    name: str = "xla"
    differentiable: bool = True

    def supports(self, network) -> bool:
        return network is not None

    def values(self, network, params, robot, humans, kinematics):
        from jaxnav import value_networks

        state, mask = value_networks.network_input(network, robot, humans, kinematics)
        return network.apply(params, state, mask)


def _xla(config=None) -> ValueBackend:
    if config is not None:
        raise ValueError(f"the xla value backend takes no options, got {config!r}")
    return XlaBackend()


def _wgmma(config=None) -> ValueBackend:
    from jaxnav.value_backends import wgmma  # imported on use: the Pallas Mosaic GPU modules load only then

    return wgmma.WgmmaBackend(config)


_FACTORIES: dict[str, Callable[[Any], ValueBackend]] = {"xla": _xla, "wgmma": _wgmma}


def names() -> tuple[str, ...]:
    """The registered backends' names, ``"xla"`` first."""
    return tuple(_FACTORIES)


def register(name: str, factory: Callable[[Any], ValueBackend]) -> None:
    """Make ``factory(config) -> ValueBackend`` available as :func:`get` ``(name, config)``."""
    if name in _FACTORIES:
        raise ValueError(f"a value backend named {name!r} is already registered")
    _FACTORIES[name] = factory


def get(backend: str | ValueBackend = "xla", config: Any = None) -> ValueBackend:
    """The backend ``backend`` names (built with its options ``config``), or ``backend`` itself if it is one."""
    if isinstance(backend, str):
        if backend not in _FACTORIES:
            raise ValueError(f"unknown value backend {backend!r}; choose one of {names()}")
        return _FACTORIES[backend](config)
    if config is not None:
        raise ValueError("config is for a backend given by name; this one is already built")
    if not isinstance(backend, ValueBackend):
        raise TypeError(f"a value backend needs name, differentiable, supports and values; got {backend!r}")
    return backend
