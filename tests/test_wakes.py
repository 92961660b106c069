"""Generated wakes by name (`envs.flow.wakes`): the name says the solver's numbers, the cache holds the file, a
missing one is generated with its own command, and a policy records the name and a checksum instead of a path."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import h5py
import pytest

import envs.flow.wakes as wakes
from envs.flow.field import FlowField, default_dataset_path
from envs.flow.wakes import SHIPPED, WakeSpec, legacy_wake, wake_checksum, wake_file, wake_name_of

ROOT = Path(__file__).resolve().parents[1]


def test_a_name_spells_the_solver_numbers_and_parses_back():
    family = WakeSpec(100.0, 32, (-16.0, 22.0, 16.0))
    assert family.name == "cylinder_re100_n32_d-16_22_16"
    large = WakeSpec(400, 32, (-16, 36, 16), (-2.5, 28.5, -10.5, 10.5))
    assert large.name == "cylinder_re400_n32_d-16_36_16_w-2.5_28.5_-10.5_10.5"
    fast = WakeSpec(200, 32, u_lattice=0.1)
    assert fast.name == "cylinder_re200_n32_d-8_22_8_u0.1"
    for spec in (family, large, fast, WakeSpec(1000, 48, (-16, 22, 16)), WakeSpec(150.5, 32, (-8, 22, 16))):
        assert WakeSpec.parse(spec.name) == spec and "," not in spec.name  # commas join a mixture's members
    # another spelling of the same numbers is the same wake, and the shipped numbers are the shipped name
    assert WakeSpec.parse("cylinder_re100.0_n32_d-16.0_22_16.00").name == family.name
    assert WakeSpec(400.0).name == WakeSpec.parse("cylinder_re400_n32_d-8_22_8").name == SHIPPED
    assert WakeSpec.parse(SHIPPED).shipped and wake_file(SHIPPED) == default_dataset_path()
    for not_a_wake in ("cylinder_re100", "double_gyre", "re100_d32.h5", "cylinder_re100_n32_d-16_22"):
        assert WakeSpec.parse(not_a_wake) is None
    with pytest.raises(ValueError, match="cylinder_re<Re>_n<cells per D>_d"):
        wake_file("cylinder_re100")


def test_the_command_is_the_wake_own_and_the_expected_time_follows_its_lattice(tmp_path):
    large = WakeSpec.parse("cylinder_re400_n32_d-16_36_16_w-2.5_28.5_-10.5_10.5")
    assert large.command(tmp_path / "w.h5", threads=2) == [
        "python", "-m", "envs.flow.cfd", "--re", "400", "--diameter-cells", "32", "--domain", "-16", "36", "16",
        "--window", "-2.5", "28.5", "-10.5", "10.5", "--out", str(tmp_path / "w.h5"), "--threads", "2"]
    assert "--window" not in WakeSpec(100, 32, (-16, 22, 16)).solver_args()  # the default window is not spelt
    assert WakeSpec(200, 32, u_lattice=0.1).solver_args()[-2:] == ["--u-lattice", "0.1"]
    # the family's Re = 100 wake took 44 min on one core (results/reynolds/generate_re100_d32_domain-16_22_16.log)
    lo, hi = WakeSpec(100, 32, (-16, 22, 16)).expected_minutes()
    assert lo < 44 < hi < 75
    small_lo, _ = WakeSpec(100).expected_minutes()
    assert small_lo < lo / 2  # the solver's own domain has 2.6 times fewer nodes


def test_the_cache_is_outside_the_repository_and_its_variables_move_it(monkeypatch, tmp_path):
    for var in ("NAVRL_WAKES", "NAVRL_CACHE", "XDG_CACHE_HOME"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert wakes.wake_cache() == tmp_path / "home" / ".cache" / "navrl" / "wakes"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert wakes.wake_cache() == tmp_path / "xdg" / "navrl" / "wakes"
    monkeypatch.setenv("NAVRL_CACHE", str(tmp_path / "navrl"))
    assert wakes.wake_cache() == tmp_path / "navrl" / "wakes"
    monkeypatch.setenv("NAVRL_WAKES", str(tmp_path / "w"))
    assert wakes.wake_cache() == tmp_path / "w"
    assert wake_file("cylinder_re100_n32_d-16_22_16") == tmp_path / "w" / "cylinder_re100_n32_d-16_22_16.h5"


def _fake_solver(calls: list):
    """A stand-in for the solver's process: the shipped wake's data written where the command asks, with the
    attributes the command's numbers give (what the solver would write), and its summary on stdout."""
    def run(cmd, **kw):
        calls.append((cmd, kw))
        out = Path(cmd[cmd.index("--out") + 1])
        shutil.copy(default_dataset_path(), out)
        x_min, x_max, half = (float(v) for v in cmd[cmd.index("--domain") + 1:cmd.index("--domain") + 4])
        with h5py.File(out, "r+") as f:
            f.attrs["re"] = float(cmd[cmd.index("--re") + 1])
            f.attrs["domain"] = [x_min, x_max, -half, half]
        return subprocess.CompletedProcess(cmd, 0, stdout=json.dumps({"out": str(out), "strouhal": 0.17}))
    return run


def test_a_missing_wake_is_generated_once_with_its_command_and_recorded(monkeypatch, tmp_path, capsys):
    calls = []
    monkeypatch.setattr(wakes, "_run_solver", _fake_solver(calls))
    monkeypatch.setenv("NAVRL_WAKES", str(tmp_path))
    monkeypatch.setenv("NAVRL_GENERATE_WAKES", "1")
    name = "cylinder_re100_n32_d-16_22_16"
    path = wakes.ensure_wake_file(name, threads=1)
    assert path == tmp_path / f"{name}.h5" and path.is_file()
    cmd, kw = calls[0]
    assert cmd[1:] == ["-m", "envs.flow.cfd", "--re", "100", "--diameter-cells", "32", "--domain", "-16", "22", "16",
                       "--out", str(path), "--threads", "1"]
    assert str(ROOT) in kw["env"]["PYTHONPATH"]  # the solver's process imports this checkout's envs
    notice = capsys.readouterr().err
    assert name in notice and "min on one core" in notice and "python -m envs.flow.cfd --re 100" in notice
    record = json.loads(path.with_suffix(".json").read_text())
    assert record["name"] == name and record["command"][0] == "python" and record["command"][3:5] == ["--re", "100"]
    assert record["sha256"] == wake_checksum(path) and record["solver_summary"]["strouhal"] == 0.17
    assert record["parameters"]["domain"] == [-16.0, 22.0, 16.0]
    assert wakes.ensure_wake_file(name) == path and len(calls) == 1  # there now: not generated again
    assert wake_name_of(path) == name  # the file's own attributes say the same wake
    # refused where generation is off, naming the command; a solver that fails says how to resume
    monkeypatch.setenv("NAVRL_GENERATE_WAKES", "0")
    with pytest.raises(FileNotFoundError, match="python -m envs.flow.cfd --re 200 --diameter-cells 32"):
        wakes.ensure_wake_file("cylinder_re200_n32_d-16_22_16")
    monkeypatch.setenv("NAVRL_GENERATE_WAKES", "1")
    monkeypatch.setattr(wakes, "_run_solver", lambda cmd, **kw: subprocess.CompletedProcess(cmd, 3, stdout=""))
    with pytest.raises(RuntimeError, match="exit code 3 .* resume"):
        wakes.ensure_wake_file("cylinder_re200_n32_d-16_22_16")


def test_a_file_is_named_by_its_attributes_and_known_by_its_fields(tmp_path):
    assert wake_name_of(default_dataset_path()) == SHIPPED
    copy = tmp_path / "mine.h5"
    shutil.copy(default_dataset_path(), copy)
    assert wake_name_of(copy) == SHIPPED and wake_checksum(copy) == wake_checksum(default_dataset_path())
    with h5py.File(copy, "r+") as f:
        f.attrs["re"], f.attrs["domain"] = 200.0, [-16.0, 22.0, -16.0, 16.0]
        f.attrs["created"] = "another day"  # the checksum is of what is sampled, not of the file's bytes
    assert wake_name_of(copy) == "cylinder_re200_n32_d-16_22_16"
    assert wake_checksum(copy) == wake_checksum(default_dataset_path())
    with h5py.File(copy, "r+") as f:
        u = f["u"][...]
        u[0, 0, 0] += 1
        f["u"][...] = u
    assert wake_checksum(copy) != wake_checksum(default_dataset_path())
    with h5py.File(copy, "r+") as f:
        f.attrs["sponge_length"] = 3.0  # a number a name does not spell: no name
    assert wake_name_of(copy) is None
    with h5py.File(copy, "r+") as f:
        del f.attrs["domain"]  # not our solver's (or from before it recorded its domain)
    assert wake_name_of(copy) is None


def test_a_missing_file_error_gives_that_wake_command():
    """The old layout's path (what policies trained before names recorded) and a name's file each get their own
    Re, domain and window in the hint, not the shipped wake's."""
    old = "/elsewhere/runs/wakes/domain-16_22_16/re100_d32.h5"
    assert legacy_wake(old) == WakeSpec(100, 32, (-16, 22, 16)) and legacy_wake("a/b.h5") is None
    with pytest.raises(FileNotFoundError) as err:
        FlowField.load(old)
    assert "cylinder_re100_n32_d-16_22_16" in str(err.value) and "--re 100" in str(err.value)
    assert "--domain -16 22 16" in str(err.value) and "--re 400" not in str(err.value)
    with pytest.raises(FileNotFoundError, match="--re 400 --diameter-cells 32 --domain -16 36 16 --window -2.5 28.5"):
        FlowField.load("/x/cylinder_re400_n32_d-16_36_16_w-2.5_28.5_-10.5_10.5.h5")
    with pytest.raises(FileNotFoundError, match="--re RE"):
        FlowField.load("/x/my_flow.h5")


def test_a_policy_records_its_wake_by_name_and_checksum(monkeypatch, tmp_path):
    """Trained on a path to our solver's wake, a policy file records the wake's name and its fields' checksum;
    `env_for` builds it from the name and warns when the file of that name is not the one trained on."""
    import torch

    from envs.navigation import task_preset
    from envs.navigation.flows import flow_name
    from navrl.experiment.export import env_for, export_policy, load_policy
    from navrl.vracer.networks import make_actor_critic

    monkeypatch.setenv("NAVRL_WAKES", str(tmp_path / "cache"))
    mine = tmp_path / "anywhere" / "my_re200.h5"
    mine.parent.mkdir()
    shutil.copy(default_dataset_path(), mine)
    with h5py.File(mine, "r+") as f:
        f.attrs["re"], f.attrs["domain"] = 200.0, [-8.0, 22.0, -16.0, 16.0]
    name = "cylinder_re200_n32_d-8_22_16"
    assert flow_name(f"{mine}, double_gyre") == f"{name},double_gyre"
    torch.manual_seed(0)
    path = export_policy(tmp_path / "p.pt", make_actor_critic(2, 1).net, {}, "flow_blind",
                         task_preset("published", flow=str(mine)))
    _, payload = load_policy(path)
    assert payload["task"]["flow"] == name and payload["flow_sha256"] == {name: wake_checksum(mine)}
    assert str(tmp_path) not in repr({k: v for k, v in payload.items() if k != "net"})
    cached = wake_file(name)
    cached.parent.mkdir(parents=True)
    shutil.copy(mine, cached)  # the same wake in this machine's cache: no warning
    import warnings

    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        env = env_for(payload, 2)
    assert not [w for w in seen if "trained on" in str(w.message)]
    assert env.flow.attrs["path"] == str(cached)
    with h5py.File(cached, "r+") as f:  # regenerated elsewhere: its last bits differ
        v = f["v"][...]
        v[0, 0, 0] += 1
        f["v"][...] = v
    with pytest.warns(UserWarning, match=f"the flow {name} .* is not the file the policy was trained on"):
        env_for(payload, 2)


def test_a_committed_re100_policy_builds_its_wake_from_its_name(monkeypatch, tmp_path):
    """`load_policy` + `env_for` on a committed Re = 100 ablation policy on a fresh clone: its payload names the
    family's Re = 100 wake, which is generated (here by a stand-in for the solver) with that wake's own numbers."""
    from navrl.experiment.export import env_for, load_policy

    calls = []
    monkeypatch.setattr(wakes, "_run_solver", _fake_solver(calls))
    monkeypatch.setenv("NAVRL_WAKES", str(tmp_path))
    monkeypatch.setenv("NAVRL_GENERATE_WAKES", "1")
    _, payload = load_policy(ROOT / "results" / "ablations" / "flow_blind_re100" / "policies" / "flow_blind_seed0.pt")
    assert payload["task"]["flow"] == "cylinder_re100_n32_d-16_22_16"
    env = env_for(payload, 4)
    cmd = calls[0][0]
    assert cmd[cmd.index("--re"):cmd.index("--out")] == ["--re", "100", "--diameter-cells", "32", "--domain", "-16",
                                                         "22", "16"]
    assert env.flow.attrs["path"] == str(tmp_path / "cylinder_re100_n32_d-16_22_16.h5")
    assert float(env.flow.attrs["re"]) == 100.0
    env_for(payload, 4)
    assert len(calls) == 1  # in the cache now


def test_adopt_copies_a_wake_into_the_cache_under_its_name(tmp_path, capsys):
    mine = tmp_path / "old" / "re100_d32.h5"
    mine.parent.mkdir()
    shutil.copy(default_dataset_path(), mine)
    with h5py.File(mine, "r+") as f:
        f.attrs["re"], f.attrs["domain"] = 100.0, [-16.0, 22.0, -16.0, 16.0]
    cache = tmp_path / "cache"
    assert wakes.main(["--cache", str(cache), "adopt", str(mine)]) == 0
    target = cache / "cylinder_re100_n32_d-16_22_16.h5"
    assert target.is_file() and wake_checksum(target) == wake_checksum(mine)
    assert json.loads(target.with_suffix(".json").read_text())["sha256"] == wake_checksum(mine)
    bare = tmp_path / "bare.h5"
    shutil.copy(mine, bare)
    with h5py.File(bare, "r+") as f:
        del f.attrs["domain"]
    assert wakes.main(["--cache", str(cache), "adopt", str(bare)]) == 1  # not a named wake: left out
    assert wakes.main(["--cache", str(cache), "list"]) == 0
    assert "cylinder_re100_n32_d-16_22_16" in capsys.readouterr().out
