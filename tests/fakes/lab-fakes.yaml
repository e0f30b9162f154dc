# The lab rig (config/lab.yaml) on fakes: the fake cRIO UDP server (tests/fakes/crio_server.py, port
# set at run time), the fake LabOne data server (fakes.labone) and pyvisa-sim for the BP4610.
# Needs tests/ on sys.path (PYTHONPATH=tests). Timeouts are generous: the fake runs the physics
# per frame on a shared machine.
rig:
  driver: lab
  name: "lab rig on fakes"
  host_paced: true   # the fakes answer each frame at once: simulated time is allowed
                     # (a host that pauses between frames needs fakes.crio_server --host-paced)
  stroke_m: 95.0e-6
  safe_current_a: 0.0
  crio:
    transport: udp
    period_s: 0.001
    udp:
      host: 127.0.0.1
      port: 5005             # replaced by the fake server's port
      local_host: 127.0.0.1
      timeout_s: 1.0
      open_timeout_s: 5.0
      watchdog_ms: 5000
      max_lost: 3
      max_stale: 3
    inputs:
      lockin_r:          {slot: 0, v_per_unit: 10.0, min_v: -0.5, max_v: 10.0}
      ref_displacement:  {slot: 1, v_per_unit: 1.0e+4}
      force:             {slot: 2, v_per_unit: 0.005}
      temperature:       {slot: 3, v_per_unit: 1.0, min_v: -40.0, max_v: 250.0}
      current:           {slot: 4, v_per_unit: 1.0}
      lockin_theta:      {slot: 5, v_per_unit: 1.0, min_v: -4.0, max_v: 4.0}
      amp_voltage:       {slot: 6, v_per_unit: 0.1}
    outputs:
      drive:             {slot: 0, v_per_unit: 1.0, safe_v: 0.0}
  lockin:
    host: fake-mfli
    port: 8004
    device: dev1234
    daq_factory: "fakes.labone:AutoFakeDAQServer"
    demod: {frequency_hz: 950.0, time_constant_s: 2.74e-4, order: 8, rate_hz: 1674.0,
            input_range_v: 1.0, excitation_v: 3.43e-3}
    output_range_v: 0.01
    auxout_r: {channel: 0, scale: 10.0, limit_lower_v: -0.5, limit_upper_v: 10.0}
    auxout_theta: {channel: 1, scale: 1.0, limit_lower_v: -4.0, limit_upper_v: 4.0}
  amplifier:
    resource: "ASRL1::INSTR"
    visa_library: "bp4610-sim.yaml@sim"    # beside drivers/lab/bp4610.py
    timeout_s: 0.5
    gain_a_per_v: 1.0
    current_limit_a: 3.0
    voltage_limit_v: 60.0
