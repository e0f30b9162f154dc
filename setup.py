"""The C accelerators (everything else is in pyproject.toml).

``drivers/sim/_fast.c``: the simulated rig's per-tick numerics (plant, lock-in, amplifier);
``ssgmt_rt/control/_fast.c``: the control law's (H⁻¹, NLMS Ĝ and FxNLMS C, GRNN window);
``ssgmt_rt/service/_wire.c``: the telemetry state frame's msgpack payload;
``ssgmt_rt/runtime/_wait.c``: the loop's deadline waits with the GIL released. Each
stands beside the Python it accelerates, which stays the reference (tests compare them). Optional: where it cannot be built (no C compiler) the install still succeeds
and the plant runs its Python code, slower (``drivers.sim.plant._fast`` is then None;
tests/unit/drivers/test_sim_plant.py fails on it, so CI notices). -ffp-contract=off: no fused multiply-add, so
the same rounding as Python's arithmetic.
"""

from setuptools import Extension, setup

FLAGS = ["-O2", "-ffp-contract=off", "-fno-fast-math"]

setup(
    ext_modules=[
        Extension("drivers.sim._fast", ["drivers/sim/_fast.c"], extra_compile_args=FLAGS, optional=True),
        Extension(
            "ssgmt_rt.control._fast", ["ssgmt_rt/control/_fast.c"], extra_compile_args=FLAGS, optional=True
        ),
        Extension(
            "ssgmt_rt.runtime._wait", ["ssgmt_rt/runtime/_wait.c"], extra_compile_args=FLAGS, optional=True
        ),
        Extension(
            "ssgmt_rt.service._wire", ["ssgmt_rt/service/_wire.c"], extra_compile_args=FLAGS, optional=True
        ),
    ]
)
