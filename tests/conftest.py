"""Test-wide settings: hypothesis runs derandomised by default, so the suite (and CI) draws the same examples on
every run; ``pytest --hypothesis-profile=explore`` draws fresh ones (and keeps a failing example in the
database, to add as an ``@example``)."""

from hypothesis import settings

settings.register_profile("default", derandomize=True, print_blob=True)
settings.register_profile("explore", derandomize=False, print_blob=True)
settings.load_profile("default")
