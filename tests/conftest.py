"""Test-wide settings.

* Hypothesis runs derandomised by default, so the suite (and CI) draws the same examples on every run;
  ``pytest --hypothesis-profile=explore`` draws fresh ones (and keeps a failing example in the database, to add
  as an ``@example``).
* JAX's persistent compilation cache is on for the whole session (``~/.cache/jaxnav/xla-tests``, or
  ``$JAXNAV_TEST_COMPILE_CACHE``; ``off`` disables it): compile time dominates the suite, and a second run of an
  unchanged test skips most of it. Cached programs are keyed by their HLO, flags and the jax version, so a change
  to the code recompiles what it touches.
"""

import os
from pathlib import Path

import jax
from hypothesis import settings

settings.register_profile("default", derandomize=True, print_blob=True)
settings.register_profile("explore", derandomize=False, print_blob=True)
settings.load_profile("default")

_cache = os.environ.get("JAXNAV_TEST_COMPILE_CACHE", str(Path.home() / ".cache" / "jaxnav" / "xla-tests"))
if _cache.lower() not in ("off", "0", "none", ""):
    jax.config.update("jax_compilation_cache_dir", _cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
