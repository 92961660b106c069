"""The lattice-Boltzmann cylinder solver and the dataset generator on small, fast cases."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from envs.flow.cfd.__main__ import main as cfd_main
from envs.flow.cfd.generate import CylinderWakeRun, RecordingPlan
from envs.flow.cfd.shedding import shedding_stats, upward_crossings
from envs.flow.cfd.solver import CylinderConfig, CylinderFlowSolver, cylinder_links, strouhal_reference
from envs.flow.field import FlowField

TINY = dict(re=100.0, diameter_cells=8, u_lattice=0.1, x_min=-4.0, x_max=10.0, half_height=4.0, sponge_length=3.0)


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="u_lattice"):
        CylinderConfig(u_lattice=0.3)
    with pytest.raises(ValueError, match="integer"):
        CylinderConfig(diameter_cells=32, x_min=-8.01)
    with pytest.raises(ValueError, match="re must be positive"):
        CylinderConfig(re=-1)


def test_viscosity_and_blockage():
    cfg = CylinderConfig()
    assert cfg.tau == pytest.approx(3 * 0.05 * 32 / 400 + 0.5)
    assert cfg.blockage <= 0.065
    assert cfg.nx == 30 * 32 + 1 and cfg.ny == 16 * 32 + 1


@pytest.mark.parametrize("cells", [16, 40])  # at 40 cells per D some nodes lie exactly on the circle
def test_bounce_back_links_are_consistent(cells):
    cfg = CylinderConfig(diameter_cells=cells)
    solid, groups = cylinder_links(cfg)
    # solid nodes approximate the disk area
    assert solid.sum().item() * cfg.dx**2 == pytest.approx(math.pi / 4, rel=0.05)
    for grp in groups:
        assert all(torch.isfinite(grp[k]).all() for k in ("w_a", "w_b", "w_c"))
        w = grp["w_a"] + grp["w_b"] + grp["w_c"]
        torch.testing.assert_close(w, torch.ones_like(w))  # interpolation weights conserve the population
        assert (grp["w_a"] > 0).all()
        assert solid.view(-1)[grp["solid"]].all() and not solid.view(-1)[grp["node"]].any()
    assert len(groups) == 8


def test_free_stream_far_upstream_is_kept():
    solver = CylinderFlowSolver(CylinderConfig(**TINY))
    solver.run(300)
    rho, ux, uy = solver.macroscopic()
    col = 2  # inside the inlet sponge, 2 cells from the inlet
    assert ux[:, col].mean().item() == pytest.approx(0.1, rel=0.02)
    assert all(torch.isfinite(p).all() for p in solver.g)


@pytest.mark.numerics
def test_checkpoint_resume_is_bit_identical(tmp_path):
    cfg = CylinderConfig(**TINY)
    a = CylinderFlowSolver(cfg)
    a.run(150)
    state = a.state_dict()
    torch.save(state, tmp_path / "s.pt")
    forces_a = a.run(60)
    b = CylinderFlowSolver(cfg)
    b.load_state_dict(torch.load(tmp_path / "s.pt", weights_only=True))
    forces_b = b.run(60)
    assert b.steps == a.steps
    torch.testing.assert_close(forces_b, forces_a, rtol=0, atol=0)
    with pytest.raises(ValueError, match="different CylinderConfig"):
        CylinderFlowSolver(CylinderConfig(**{**TINY, "re": 200.0})).load_state_dict(state)


def test_a_diverging_run_stops_with_a_clear_error(tmp_path):
    cfg = CylinderConfig(**{**TINY, "re": 1e6})  # tau -> 1/2: unstable
    plan = RecordingPlan(window=(-2.0, 6.0, -2.0, 2.0), store_spacing=0.125, min_time=1.0, max_time=50.0)
    run = CylinderWakeRun(cfg, plan, tmp_path / "x.h5", compile=False, progress=False)
    with pytest.raises(FloatingPointError, match="diverged"):
        run.run()
    assert not run.checkpoint.exists()


def test_shedding_stats_on_a_known_signal():
    t = np.linspace(0, 50, 20001)
    cl = 1.1 * np.sin(2 * np.pi * t / 4.5 + 0.3)
    cd = 1.4 + 0.1 * np.cos(4 * np.pi * t / 4.5)
    crossings = upward_crossings(t, cl)
    np.testing.assert_allclose(np.diff(crossings), 4.5, rtol=1e-5)
    s = shedding_stats(t, cd, cl, last_cycles=6)
    assert s.strouhal == pytest.approx(1 / 4.5, rel=1e-5)
    assert s.cl_amplitude == pytest.approx(1.1, rel=1e-3)
    assert s.cd_mean == pytest.approx(1.4, abs=1e-3)
    assert s.period_spread < 1e-4 and s.ptp_spread < 1e-3
    assert shedding_stats(t[:100], cd[:100], cl[:100]) is None


def test_resume_through_the_command_line(tmp_path, capsys):
    out = tmp_path / "tiny.h5"
    args = [
        "--re",
        "100",
        "--diameter-cells",
        "8",
        "--u-lattice",
        "0.1",
        "--domain",
        "-4",
        "10",
        "4",
        "--sponge-length",
        "3",
        "--window",
        "-2",
        "6",
        "-2",
        "2",
        "--store-spacing",
        "0.125",
        "--out",
        str(out),
        "--no-compile",
        "--quiet",
        "--min-time",
        "1",
        "--threads",
        "1",
    ]
    with pytest.raises(RuntimeError, match="did not become periodic"):
        cfd_main([*args, "--max-time", "3"])
    ckpt = out.with_suffix(".ckpt")
    assert ckpt.exists()
    state = torch.load(ckpt, weights_only=True)
    assert state["solver"]["steps"] > 0
    # a second call picks up where the first stopped instead of starting afresh
    with pytest.raises(RuntimeError, match="did not become periodic"):
        cfd_main([*args, "--max-time", "5"])
    assert "resuming from" in capsys.readouterr().err
    assert torch.load(ckpt, weights_only=True)["solver"]["steps"] > state["solver"]["steps"]


def test_coarse_re100_sheds_at_the_right_strouhal_number(tmp_path):
    """Re = 100 at 16 cells per D (3 % blockage): shedding appears and St is within 5 % of Henderson's fit."""
    torch.manual_seed(0)
    cfg = CylinderConfig(re=100.0, diameter_cells=16, u_lattice=0.1, x_min=-8.0, x_max=18.0, half_height=16.0)
    plan = RecordingPlan(snapshots_per_period=8, window=(-2.0, 10.0, -4.0, 4.0), min_time=20.0, max_time=250.0)
    run = CylinderWakeRun(cfg, plan, tmp_path / "re100.h5", compile=True, progress=False)
    path = run.run()
    flow = FlowField.load(path, channels=("u", "v", "omega", "p"), area=(-2.0, 10.0, -4.0, 4.0))
    a = flow.attrs
    st_ref = strouhal_reference(100.0)
    assert abs(a["strouhal"] / st_ref - 1) < 0.05, a["strouhal"]
    assert a["cl_amplitude"] > 0.2  # shedding, not a steady symmetric wake
    assert a["periodicity_error"] < 0.01
    assert a["lift_ptp_spread"] < 0.01
    assert flow.n_t == 8 and flow.period == pytest.approx(a["shedding_period"])
    assert not run.checkpoint.exists()  # removed once the dataset is written


def test_acceptance_ranges_follow_the_reynolds_number():
    """The force ranges move with Re (the issue's Re = 200 wake, C_l 0.72, was failed against Re = 400's range);
    outside the references' Re the forces are reported, not judged; St is always judged against Henderson's fit."""
    from envs.flow.cfd.validate import check, force_reference

    assert force_reference(400) == (1.40, 1.10) and force_reference(100) == (1.33, 0.33)
    assert force_reference(1000) is None and force_reference(50) is None
    rows = {r[0]: r for r in check({"re": 200, "strouhal": 0.2025, "cd_mean": 1.41, "cl_amplitude": 0.72})}
    assert rows["C_l amplitude"][-1] is True and rows["mean C_d"][-1] is True
    assert rows["St"][-1] is False  # +3.4 % from Henderson's 0.1958: outside 3 %
    at_400 = {r[0]: r for r in check({"re": 400, "cd_mean": 1.55, "cl_amplitude": 1.13})}
    assert at_400["mean C_d"][2:4] == pytest.approx((1.302, 1.694)) and at_400["C_l amplitude"][-1] is True
    assert check({"re": 200, "cl_amplitude": 1.13})[0][-1] is False  # Re = 400's lift is too strong at Re = 200
    far = {r[0]: r for r in check({"re": 1000, "strouhal": 0.24, "cd_mean": 1.5})}
    assert far["mean C_d"][-1] is None and far["St"][-1] is True


def test_wake_family_paths_commands_and_the_shipped_wake_validates(tmp_path):
    from envs.flow.field import default_dataset_path
    from navrl.studies.reynolds import ensure_wake, generate_command, validate_wake, wake_path

    assert wake_path(400.0, tmp_path) == default_dataset_path()
    assert wake_path(200.0, tmp_path) == tmp_path / "cylinder_re200_n32_d-8_22_8.h5"  # named by what it is
    assert ensure_wake(400.0, tmp_path) == default_dataset_path()  # shipped: nothing generated
    tall = tmp_path / "cylinder_re400_n32_d-8_22_16.h5"  # a taller domain at Re = 400 is not the shipped wake
    assert wake_path(400.0, tmp_path, domain=(-8, 22, 16)) == tall
    assert wake_path(400.0, tmp_path, domain=(-8, 22, 8)) == default_dataset_path()  # the default domain is
    cmd = generate_command(1000.0, tmp_path / "x.h5", 48, threads=1, domain=(-8, 22, 16))
    assert cmd[1:] == ["-m", "envs.flow.cfd", "--re", "1000", "--diameter-cells", "48", "--domain", "-8", "22",
                       "16", "--out", str(tmp_path / "x.h5"), "--threads", "1"]
    v = validate_wake(default_dataset_path())
    assert v["ok"] and v["results"]["re"] == 400 and {c["quantity"] for c in v["checks"]} >= {"St", "mean C_d"}


def test_the_family_is_generated_in_its_own_domain_except_the_shipped_wake(tmp_path):
    import json
    import shutil
    import subprocess
    import sys

    from envs.flow.field import default_dataset_path
    from navrl.studies.reynolds import FAMILY_DOMAIN, family_domain, wake_path

    assert family_domain(200.0) == FAMILY_DOMAIN == (-16.0, 22.0, 16.0)
    assert family_domain(400.0) is None  # the shipped wake
    assert family_domain(400.0, (-16, 22, 16)) == FAMILY_DOMAIN and family_domain(200.0, (-8, 22, 8)) is None
    assert wake_path(100.0, tmp_path, domain=family_domain(100.0)) == tmp_path / "cylinder_re100_n32_d-16_22_16.h5"
    # the recipe looks for (and would generate) Re = 200 there by default: a file put there is the one it validates
    # (the shipped wake's data, its attributes saying what that name's file says), recorded by its name
    import h5py

    member = tmp_path / "cylinder_re200_n32_d-16_22_16.h5"
    shutil.copy(default_dataset_path(), member)
    with h5py.File(member, "r+") as f:
        f.attrs["re"], f.attrs["domain"] = 200.0, [-16.0, 22.0, -16.0, 16.0]
    root = Path(__file__).resolve().parents[1]
    run = subprocess.run([sys.executable, str(root / "recipes" / "reynolds_family.py"), "validate", "--re", "200",
                          "400", "--data-dir", str(tmp_path), "--out", str(tmp_path / "v")],
                         capture_output=True, text=True, timeout=300)
    report = json.loads((tmp_path / "v" / "validation.json").read_text())
    assert report["wakes"]["200"]["wake"] == "cylinder_re200_n32_d-16_22_16", run.stderr
    assert report["wakes"]["400"]["wake"] == "cylinder_re400"
    assert str(tmp_path) not in json.dumps(report)  # a record names wakes, not where this machine keeps them


def test_policies_are_grouped_by_the_wakes_they_were_trained_on(tmp_path):
    """`reynolds_family.py evaluate` labels each curve with the Re its policies learned (a mixture has several)."""
    import csv
    import shutil
    import subprocess
    import sys

    import h5py

    from envs.flow.field import default_dataset_path
    from navrl.studies.reynolds import trained_reynolds

    re200 = tmp_path / "re200.h5"
    shutil.copy(default_dataset_path(), re200)
    with h5py.File(re200, "r+") as f:
        f.attrs["re"] = 200.0
    assert trained_reynolds({"task": {}}) == (400.0,)  # policy files from before flows were recorded
    assert trained_reynolds({"task": {"flow": f"{re200}, cylinder_re400"}}) == (200.0, 400.0)
    assert trained_reynolds({"task": {"flow": "double_gyre"}}) is None
    gone = tmp_path / "elsewhere" / "domain-16_40_8"  # trained on another machine: read from `wake_path`'s name
    assert trained_reynolds({"task": {"flow": f"{gone}/re100_d32.h5,{gone}/re1000_d48.h5"}}) == (100.0, 1000.0)
    assert trained_reynolds({"task": {"flow": f"{gone}/my_wake.h5"}}) is None
    assert trained_reynolds({"task": {"flow": "cylinder_re100_n32_d-16_40_8,cylinder_re400"}}) == (100.0, 400.0)

    root = Path(__file__).resolve().parents[1]
    policy = root / "results" / "study_published" / "policies" / "velocity_seed0.pt"
    out = tmp_path / "out"
    run = subprocess.run([sys.executable, str(root / "recipes" / "reynolds_family.py"), "evaluate", str(policy),
                          "--wake", "cylinder_re400", str(re200), "--episodes", "16", "--out", str(out)],
                         capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert run.returncode == 0, run.stderr
    rows = list(csv.DictReader(open(out / "success_vs_re.csv")))
    assert [(r["trained_on_re"], r["re"], r["episodes"], r["flow"]) for r in rows] == [  # wakes by their names
        ("400", "200.0", "16", "cylinder_re200_n32_d-8_22_8"), ("400", "400.0", "16", "cylinder_re400")]
    assert all(0 <= float(r["success_percent"]) <= 100 for r in rows)
    assert (out / "success_vs_re.png").stat().st_size > 0


def test_wake_files_are_keyed_by_the_reynolds_number_they_record(tmp_path):
    import shutil

    import h5py

    from envs.flow.field import default_dataset_path
    from navrl.studies.reynolds import wakes_from_files

    assert wakes_from_files(["cylinder_re400"]) == {400.0: default_dataset_path()}
    with pytest.raises(ValueError, match="no wake file"):
        wakes_from_files([tmp_path / "missing.h5"])
    with pytest.raises(ValueError, match="two wakes at Re = 400"):
        wakes_from_files(["cylinder_re400", default_dataset_path()])
    bare = tmp_path / "bare.h5"
    shutil.copy(default_dataset_path(), bare)
    with h5py.File(bare, "r+") as f:
        del f.attrs["re"]
    with pytest.raises(ValueError, match="records no Reynolds number"):
        wakes_from_files([bare])

    import json
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]  # validating given files reports no other Re as missing
    run = subprocess.run([sys.executable, str(root / "recipes" / "reynolds_family.py"), "validate", "--wake",
                          "cylinder_re400", "--out", str(tmp_path / "v")], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr + run.stdout
    report = json.loads((tmp_path / "v" / "validation.json").read_text())
    assert list(report["wakes"]) == ["400"] and report["not_generated"] == []


def test_validating_another_dataset_draws_beside_it_not_over_the_docs_figure(tmp_path, monkeypatch, capsys):
    import shutil

    from envs.flow.cfd.validate import main
    from envs.flow.field import default_dataset_path

    other = tmp_path / "data" / "mine.h5"
    other.parent.mkdir()
    shutil.copy(default_dataset_path(), other)
    monkeypatch.chdir(tmp_path)
    main([str(other)])
    assert (tmp_path / "data" / "mine_validation.png").stat().st_size > 0
    assert not (tmp_path / "docs").exists()
    assert "figure: " + str(tmp_path / "data" / "mine_validation.png") in capsys.readouterr().out


def test_validation_as_json_writes_no_figure_unless_asked(tmp_path, monkeypatch, capsys):
    import json
    import shutil

    from envs.flow.cfd.validate import main
    from envs.flow.field import default_dataset_path

    other = tmp_path / "mine.h5"
    shutil.copy(default_dataset_path(), other)
    monkeypatch.chdir(tmp_path)
    main([str(other), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert out["figure"] is None and not list(tmp_path.glob("*.png"))
    main([str(other), "--json", "--figure", str(tmp_path / "f.png")])
    assert json.loads(capsys.readouterr().out)["figure"] == str(tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 0
