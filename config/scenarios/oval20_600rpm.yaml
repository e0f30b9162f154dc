# An oval piston, 20 µm peak-to-valley (2 lobes per revolution), turned at 600 rpm: the profile is
# 20 Hz. The tool follows the spindle angle (latency-compensated encoder prediction) and learns the
# error that repeats every revolution. Figures: docs/RESULTS.md, "Spindle machining".
loop_hz: 1000
mode: hybrid
duration_s: 6.0
score_after_s: 3.0
spindle:
  speed_rpm: 600
  counts_per_rev: 16384
  latency_s: 0.001
trajectory:
  kind: profile
  offset_um: 40.0
  lobes: 2
  pv_um: 20.0
  lead_in_revs: 2
  learning: {enabled: true}
