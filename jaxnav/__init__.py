"""jaxnav core: pure-functional pytrees, geometry, kinematics and crowd models in JAX.

Everything in this package is a pure function of pytrees. Static structure (array sizes, which
models are in play) lives in Python objects; everything that changes or is swept is a pytree.
"""

__version__ = "0.1.0"
