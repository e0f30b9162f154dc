"""The loop's and the daemon's stand-ins, kept importable as ``standins_loop`` for the tests (and
for ``controller_factory: standins_loop:laser_pi_factory``): they live in
ssgmt_rt/testing/standins.py."""

from ssgmt_rt.testing.standins import (  # noqa: F401  (re-exported)
    GAIN_UM_PER_A,
    R0_V,
    SENS_V_PER_UM,
    FirstOrderRig,
    LaserPIController,
    SineTrajectory,
    StandinController,
    laser_pi_factory,
)
