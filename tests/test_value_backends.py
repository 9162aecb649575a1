"""The value backend registry (jaxnav.value_backends) and the planner's use of it."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from jaxnav import value_backends, value_networks
from jaxnav.planner import Planner
from tests.sarl_helpers import WORKERS, random_agents


def test_the_registry_names_xla_first_and_builds_by_name():
    assert value_backends.names()[0] == "xla" and "wgmma" in value_backends.names()
    xla = value_backends.get("xla")
    assert isinstance(xla, value_backends.ValueBackend) and xla.name == "xla" and xla.differentiable
    assert value_backends.get() == xla
    assert value_backends.get(xla) is xla  # a backend passes through
    wgmma = value_backends.get("wgmma")
    assert isinstance(wgmma, value_backends.ValueBackend) and wgmma.name == "wgmma" and not wgmma.differentiable


def test_the_registry_refuses_unknown_names_foreign_objects_and_stray_options():
    with pytest.raises(ValueError, match="unknown value backend 'triton'.*'xla'.*'wgmma'"):
        value_backends.get("triton")
    with pytest.raises(TypeError, match="value backend"):
        value_backends.get(object())
    with pytest.raises(ValueError, match="takes no options"):
        value_backends.get("xla", {"tile": 64})
    with pytest.raises(ValueError, match="by name"):
        value_backends.get(value_backends.XlaBackend(), {"tile": 64})
    with pytest.raises(TypeError, match="WgmmaConfig"):
        value_backends.get("wgmma", {"tail": "xla"})
    with pytest.raises(ValueError, match="already registered"):
        value_backends.register("xla", lambda config: value_backends.XlaBackend())


@pytest.mark.parametrize("kinematics", ["holonomic", "unicycle"])
@pytest.mark.parametrize("name", ["sarl", "lm_sarl", "cadrl"])
def test_the_xla_backend_is_the_flax_network_on_its_input(name, kinematics):
    network = value_networks.make_value_network(name)
    params = value_networks.init_params(network, jax.random.key(0), WORKERS)
    robots, humans = random_agents(jax.random.key(1), 6)
    backend = value_backends.get("xla")
    assert backend.supports(network)
    got = jax.vmap(lambda r, h: backend.values(network, params, r, h, kinematics))(robots, humans)
    want = jax.vmap(lambda r, h: network.apply(params, *value_networks.network_input(network, r, h, kinematics)))(
        robots, humans
    )
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_the_planner_takes_a_backend_by_name_or_object_and_refuses_one_that_cannot_compute_its_network():
    network = value_networks.make_value_network("sarl")
    params = value_networks.init_params(network, jax.random.key(0), WORKERS)
    robots, humans = random_agents(jax.random.key(2), 4)
    by_name, by_object = Planner(network=network), Planner(network=network, value_backend=value_backends.XlaBackend())
    assert by_name.value_backend == by_object.value_backend == value_backends.XlaBackend()
    np.testing.assert_array_equal(
        np.asarray(jax.vmap(lambda r, h: by_name.values(params, r, h))(robots, humans)),
        np.asarray(
            jax.vmap(lambda r, h: network.apply(params, *value_networks.network_input(network, r, h)))(robots, humans)
        ),
    )
    with pytest.raises(ValueError, match="unknown value backend"):
        Planner(network=network, value_backend="fused")
    with pytest.raises(ValueError, match="'wgmma' value backend does not compute"):
        Planner(network=value_networks.make_value_network("lm_sarl"), value_backend="wgmma")
    assert Planner(value_backend="wgmma").network is None  # DWA only: no value is ever computed
