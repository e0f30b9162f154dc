# The 20 µm oval at 600 rpm in a steel cut (finishing: a_p 0.5 mm, f 0.1 mm/rev, k_s 2 100 N/mm²,
# ~40 N along the tool axis) whose force varies 1× and 2× per revolution (runout, the oval's own
# depth): an error that repeats every revolution, which the angle-indexed learning removes from
# revolution to revolution. Figures: docs/RESULTS.md, "Spindle machining".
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
cutting:
  engage_at_s: 0.0
  material: steel
  depth_mm: 0.5
  feed_mm_per_rev: 0.1
  radial_ratio: 0.4
  spindle_hz: 10
  harmonics: [{order: 1, amplitude_rel: 0.2}, {order: 2, amplitude_rel: 0.3}]
  noise_rel: 0.0
  seed: 1
