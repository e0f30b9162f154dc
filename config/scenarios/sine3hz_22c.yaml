# Paper Table 3: sinusoidal trajectory, 20 um amplitude, 3 Hz, 22 degC (scored after 3 s of tracking)
rig: {temperature_c: 22, seed: 1, variation: 0.0}
loop_hz: 1000
mode: hybrid
calibration: auto
trajectory: {kind: sine, amplitude_um: 20, frequency_hz: 3, offset_um: 40}
duration_s: 10
score_after_s: 3
