"""``ssgmt characterize``: the paper's rig experiments on the simulated rig (work in progress)."""

from __future__ import annotations

# ---- experiment protocols (shared with scripts/fit_sensing.py, which calibrates to them) ----
#: Fig. 8: from the bias point down to SWEEP_START_KAM, then up through these H_a (kA/m)
SWEEP_START_KAM = 2.0
SWEEP_H_A_KAM = (2.0, 5.0, 8.0, 11.0, 14.0, 17.0, 20.0, 25.0, 30.0, 35.0, 40.0, 50.0, 60.0, 70.0,
                 80.0, 90.0, 100.0)
SWEEP_TARGET_KAM = (17.0, 100.0)
SWEEP_FREQUENCIES_HZ = (850.0, 900.0, 950.0, 1000.0, 1050.0)
#: Fig. 7: from the bias point down to RESONANCE_START_KAM, then up through these H_a (kA/m)
RESONANCE_START_KAM = 10.0
RESONANCE_H_A_KAM = (10.0, 15.0, 17.0, 20.0, 22.0, 25.0, 30.0, 40.0, 50.0, 70.0, 100.0)
RESONANCE_F_MIN_HZ, RESONANCE_F_MAX_HZ = 750.0, 1250.0


def register(subparsers, parent) -> None:
    p = subparsers.add_parser("characterize", parents=[parent],
                              help="run the paper's rig experiments on the simulated rig")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--plot", metavar="DIR", default=None, help="write PNG figures into DIR")
    p.set_defaults(func=run)


def run(args) -> int:
    from ssgmt_rt.cli import UserError

    raise UserError("characterize is not implemented yet (issue 2, in progress)")
