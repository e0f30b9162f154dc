# A free-form surface from the grid in profiles/freeform_grid.yaml (4 bumps around, 16 µm PV, turning along
# z), cut at 600 rpm with the carriage feeding 50 µm per revolution (3 mm in 60 revolutions).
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
  kind: surface
  file: profiles/freeform_grid.yaml
  offset_um: 40.0
  feed_um_per_rev: 50.0
  lead_in_revs: 2
  learning: {enabled: true}
