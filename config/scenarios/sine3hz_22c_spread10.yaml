# A unit with +-10 % parameter spread (seeded): bar RRMS <= 2 %
rig: {temperature_c: 22, seed: 7, variation: 0.1}
loop_hz: 1000
mode: hybrid
calibration: auto
trajectory: {kind: sine, amplitude_um: 20, frequency_hz: 3, offset_um: 40}
duration_s: 10
score_after_s: 3
