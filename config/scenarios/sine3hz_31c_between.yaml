# Between calibrated temperatures (22 and 40 degC): bar RRMS <= 2 %
# Calibrated on the nominal unit with seed 1 (the Table 3 rows' calibration); this run's noise is seed 2.
rig: {temperature_c: 31, seed: 2, variation: 0.0}
calibration_rig: {seed: 1, variation: 0.0}
loop_hz: 1000
mode: hybrid
calibration: auto
trajectory: {kind: sine, amplitude_um: 20, frequency_hz: 3, offset_um: 40}
duration_s: 10
score_after_s: 3
