# Paper Table 3: swept-frequency trajectory 0.1-5 Hz, 20 um amplitude, 40 degC (scored after 3 s of tracking)
rig: {temperature_c: 40, seed: 1, variation: 0.0}
loop_hz: 1000
mode: hybrid
calibration: auto
trajectory: {kind: sweep, amplitude_um: 20, f0_hz: 0.1, f1_hz: 5, offset_um: 40, duration_s: 20}
duration_s: 20
score_after_s: 3
