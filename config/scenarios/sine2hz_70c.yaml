# Paper Table 3: sinusoidal trajectory, 20 um amplitude, 2 Hz, 70 degC (scored after 3 s of tracking)
rig: {temperature_c: 70, seed: 1, variation: 0.0}
loop_hz: 1000
mode: hybrid
calibration: auto
trajectory: {kind: sine, amplitude_um: 20, frequency_hz: 2, offset_um: 40}
duration_s: 10
score_after_s: 3
