"""The control core (pure numerics: no I/O, no clocks; state explicit).

- :mod:`.hysteresis`: unilateral play operators, the polynomial-input Prandtl–Ishlinskii model
  (forward and inverse), monotone identification.
- :mod:`.nlms`: NLMS identification of Ĝ, the filtered-reference NLMS controller C, offline FIR fits.
- :mod:`.grnn`: the GRNN self-sensing estimator, LOO-CV σ, the temperature table.
- :mod:`.trajectory`: desired-displacement generators and their validation.
- :mod:`.composite`: the per-tick composite controller (modes open_loop, feedforward, hybrid,
  hybrid_feedback).
- :mod:`.params`: the versioned parameter file the calibration writes and the controller loads.

The per-tick numerics (GRNN window, PI step of every level, NLMS Ĝ and FxNLMS C) are small
kernels written in Python with numpy (the reference) and in C (``_fast.c``, built by ``pip install``;
the same steps one element at a time: bit for bit for H⁻¹, to rounding for the sums), which runs
where built.
"""
