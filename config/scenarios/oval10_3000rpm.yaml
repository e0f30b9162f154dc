# An oval, 10 µm peak-to-valley, at 3 000 rpm: the profile is 100 Hz, the top of the tool's band.
# Figures: docs/RESULTS.md, "Spindle machining".
loop_hz: 1000
mode: hybrid
duration_s: 5.0
score_after_s: 3.0
spindle:
  speed_rpm: 3000
  counts_per_rev: 16384
  latency_s: 0.001
trajectory:
  kind: profile
  offset_um: 40.0
  lobes: 2
  pv_um: 10.0
  lead_in_revs: 8
  learning: {enabled: true}
