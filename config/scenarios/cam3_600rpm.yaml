# A three-lobe cam, 20 µm peak-to-valley, at 600 rpm: the profile is 30 Hz.
# Figures: docs/RESULTS.md, "Spindle machining".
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
  lobes: 3
  pv_um: 20.0
  lead_in_revs: 2
  learning: {enabled: true}
