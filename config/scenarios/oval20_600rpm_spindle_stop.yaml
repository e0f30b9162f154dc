# The 20 µm oval at 600 rpm, and the spindle stops mid-cut: 3 s after the trajectory's start it
# runs down to 0 rpm in 0.5 s. The supervisor latches spindle.stopped, ramps the current to the safe value and
# the tool retracts to its rest position; the report's form_error.retract says how far and how fast
# (docs/RELIABILITY.md, "The spindle").
loop_hz: 1000
mode: hybrid
duration_s: 4.0
score_after_s: 1.0
spindle:
  speed_rpm: 600
  counts_per_rev: 16384
  latency_s: 0.001
spindle_events: [{at_s: 3.0, rpm: 0, ramp_s: 0.5}]
trajectory:
  kind: profile
  offset_um: 40.0
  lobes: 2
  pv_um: 20.0
  lead_in_revs: 2
