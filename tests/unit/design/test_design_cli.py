"""`ssgmt design evaluate` and `ssgmt design optimize` through the real command line."""

import json


from ssgmt_rt.cli import COMMAND_MODULES, main

SMALL = ["--population", "12", "--generations", "6", "--swarm", "8", "--iterations", "10"]


def run(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_design_is_a_registered_command():
    assert "ssgmt_rt.cli.design" in COMMAND_MODULES


def test_evaluate_table_of_the_selected_design(capsys):
    rc, out, _ = run(capsys, "design", "evaluate")
    assert rc == 0
    assert "r_m 5  r_ca2 11  l_ca 105  d_ca 0.4  l_cs 20  t_y 2" in out
    assert "N_ca, drive-coil turns (eq. 1)" in out and " 3261 " in out
    assert "30.686 kA/m/A" in out and "22.43 Ohm" in out
    assert "feasible: yes" in out


def test_evaluate_json_with_an_override(capsys):
    rc, out, _ = run(capsys, "design", "evaluate", "--json", "--d-ca-mm", "0.45")
    assert rc == 0
    data = json.loads(out)
    assert data["params_mm"]["d_ca"] == 0.45 and data["params_mm"]["r_m"] == 5.0
    assert set(data["objectives"]) == {"h_rod_am", "n_cs", "f_m_hz", "w_ca_w", "w_yl_w", "m_kg"}
    field = next(c for c in data["constraints"] if c["name"] == "coil_peak_field")
    assert field["value"] < 100e3 and field["ok"] is False
    assert data["feasible"] is False


def test_evaluate_outside_the_bounds_says_which(capsys):
    rc, out, _ = run(capsys, "design", "evaluate", "--r-m-mm", "9")
    assert rc == 0
    line = next(ln for ln in out.splitlines() if ln.strip().startswith("r_m_max"))
    assert "VIOLATED" in line and "feasible: no" in out


def test_unphysical_design_and_bad_config_are_one_line_errors(capsys, tmp_path):
    rc, _, err = run(capsys, "design", "evaluate", "--r-ca2-mm", "4")
    assert rc == 2 and "r_ca2" in err and "Traceback" not in err
    bad = tmp_path / "d.yaml"
    bad.write_text("design:\n  assumptions:\n    peak_current_a: -1\n")
    rc, _, err = run(capsys, "design", "evaluate", "--config", str(bad))
    assert rc == 2 and "design.assumptions.peak_current_a: must be > 0" in err
    rc, _, err = run(capsys, "design", "optimize", "--swarm", "2")
    assert rc == 2 and "--swarm" in err


def test_optimize_same_seed_same_front_progress_on_stderr(capsys):
    rc, out1, err = run(capsys, "design", "optimize", "--json", "--seed", "5", "--no-check", *SMALL)
    assert rc == 0
    assert "pareto (NSGA-III) 6/6" in err and "weighted sum (PSO) 10/10" in err
    rc, out2, _ = run(capsys, "design", "optimize", "--json", "--seed", "5", "--no-check", *SMALL)
    a, b = json.loads(out1), json.loads(out2)
    assert a["front"]["params_mm"] == b["front"]["params_mm"] and a["front"]["n"] > 0
    assert a["weighted_sum"] == b["weighted_sum"]
    assert a["seed"] == 5


def test_optimize_text_plot_and_csv(capsys, tmp_path):
    png, csv = tmp_path / "front.png", tmp_path / "front.csv"
    rc, out, _ = run(
        capsys, "design", "optimize", "--seed", "1", "--plot", str(png), "--front-csv", str(csv), *SMALL
    )
    assert rc == 0
    assert "Pareto front" in out and "weighted-sum optimum" in out and "is Table 1 Pareto-optimal" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    rows = csv.read_text().splitlines()
    assert rows[0].startswith("r_m_mm,r_ca2_mm") and len(rows) > 2


def test_optimize_refuses_an_unwritable_plot_before_running(capsys, tmp_path):
    rc, _, err = run(capsys, "design", "optimize", "--plot", str(tmp_path / "no" / "x.png"), *SMALL)
    assert rc == 2 and "does not exist" in err and "pareto" not in err
