"""The small parameter file of the daemon tests, kept importable as ``standins_models``: it lives
in ssgmt_rt/testing/standin_models.py."""

from ssgmt_rt.testing.standin_models import tiny_models  # noqa: F401  (re-exported)
