# The 20 µm oval of oval20_1500rpm.yaml with the spindle ramping from 1 425 to 1 575 rpm (±5 %)
# through the run (from the trajectory's start, over 5.5 s): the angle prediction follows the acceleration, the learned correction is
# indexed by angle and needs no relearning as the speed changes. speed_margin 0.15: the check
# before motion allows for the ramp. Figures: docs/RESULTS.md, "Spindle machining".
loop_hz: 1000
mode: hybrid
duration_s: 5.0
score_after_s: 3.0
spindle:
  speed_rpm: 1425
  counts_per_rev: 16384
  latency_s: 0.001
spindle_events: [{at_s: 0.0, rpm: 1575, ramp_s: 5.5}]
trajectory:
  kind: profile
  offset_um: 40.0
  lobes: 2
  pv_um: 20.0
  lead_in_revs: 4
  speed_margin: 0.15
  learning: {enabled: true}
