# An oval piston, 20 µm peak-to-valley (2 lobes per revolution), turned at 1 500 rpm: the profile is
# 50 Hz. Angle from the 16 384-count encoder, its 1 ms latency predicted away; angle-indexed
# learning on. Figures: docs/RESULTS.md, "Spindle machining".
loop_hz: 1000
mode: hybrid
duration_s: 5.0
score_after_s: 3.0
spindle:
  speed_rpm: 1500
  counts_per_rev: 16384
  latency_s: 0.001
trajectory:
  kind: profile
  offset_um: 40.0
  lobes: 2
  pv_um: 20.0
  lead_in_revs: 4
  learning: {enabled: true}
