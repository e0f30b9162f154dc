"""Run the lab rig on fakes outside the tests.

PYTHONPATH=tests python -m fakes.serve_lab --out /tmp/lab-on-fakes.yaml
    starts the fake cRIO (SimRig physics), writes a configuration whose rig section points at it
    (fake LabOne, pyvisa-sim BP4610) and serves until Ctrl-C; any ``ssgmt ... --config`` that
    builds its rig with drivers.registry.rig_from_config can then use it (keep PYTHONPATH=tests).

PYTHONPATH=tests python -m fakes.serve_lab --demo [--seconds 3]
    closes a plain PI loop on the laser displacement through the fakes (a stand-in for the
    project's controller) tracking 40 + 20 sin(2 pi 3 t) um, and prints the tracking RMS after
    the first 0.5 s, the same on the SimRig directly, and the mean host time per tick.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time

import numpy as np
import yaml

from drivers.registry import rig_from_config
from ssgmt_rt.config import default_config_path, read_yaml

from . import LAB_FAKES_CONFIG, lab_fakes_config, start_crio_server

SIM_CONFIG = default_config_path("sim.yaml")


def pi_track(rig, seconds: float) -> tuple[float, float]:
    n = int(round(seconds * 1000))
    rig.open(1e-3)
    rig.enable_output(True)
    t = np.arange(n) * 1e-3
    d = 40e-6 + 20e-6 * np.sin(2 * np.pi * 3.0 * t)
    x = np.empty(n)
    integ = 0.0
    s = rig.read()
    t0 = time.perf_counter()
    for k in range(n):
        e = d[k] - s.ref_displacement_m
        integ += e
        rig.write(float(np.clip(0.4 + 1e4 * e + 1e4 * integ, -1.5, 2.5)))
        s = rig.read()
        x[k] = s.ref_displacement_m
    per_tick = (time.perf_counter() - t0) / n
    rig.close()
    err = (d - x)[500:]
    return float(np.sqrt(np.mean(err**2))), per_tick


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="the lab rig on fakes")
    p.add_argument("--out", default=None, help="write the rig configuration here and serve")
    p.add_argument("--demo", action="store_true", help="run the PI tracking demo and exit")
    p.add_argument("--seconds", type=float, default=3.0)
    args = p.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    # The fake cRIO is host-paced like the configuration written (rig.host_paced: true): ssgmt
    # calibrate fits between frames in simulated time, which must not trip the target's watchdog.
    # It serves for as long as this process runs; each host session gets a fresh plant.
    fake_args = (LAB_FAKES_CONFIG, "--host-paced")
    with start_crio_server(
        *fake_args, physics="sim", sim_config=SIM_CONFIG, idle_exit_s=60.0 if args.demo else 1e9
    ) as port:
        if args.demo:
            rms_lab, tick_lab = pi_track(rig_from_config(lab_fakes_config(udp_port=port)), args.seconds)
            rms_sim, tick_sim = pi_track(rig_from_config(read_yaml(SIM_CONFIG)["rig"]), args.seconds)
            print(f"3 Hz sine, 20 um amplitude, PI on the laser, {args.seconds:g} s (RMS after 0.5 s):")
            print(
                f"  lab rig on fakes: RMS {rms_lab * 1e6:.3f} um, {tick_lab * 1e6:.0f} us per tick "
                "(UDP round trip + SimRig in the fake)"
            )
            print(f"  SimRig directly:  RMS {rms_sim * 1e6:.3f} um, {tick_sim * 1e6:.0f} us per tick")
            return 0
        out = args.out or "lab-on-fakes.yaml"
        with open(out, "w") as f:
            yaml.safe_dump({"rig": lab_fakes_config(udp_port=port)}, f, sort_keys=False)
        print(f"fake cRIO on 127.0.0.1:{port}; configuration written to {out}; Ctrl-C to stop", flush=True)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            return 0


if __name__ == "__main__":
    sys.exit(main())
