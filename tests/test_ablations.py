"""The ablation table: each ablation's 5-seed result against its baseline study, from the study's own files."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from navrl.studies.ablations import ABLATIONS, compare, wake_share

ROOT = Path(__file__).resolve().parents[1]


def _recipe(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "recipes" / "ablations.py"), *args], capture_output=True,
                          text=True, timeout=120)


def _study(folder: Path, swimmer: str, successes: list[float], timeouts: float = 0.0, length: int = 50) -> None:
    """A study's runs.csv (final success, exits, timeouts; 1,000 training episodes of `length` steps a seed) and its
    periodic evaluations."""
    folder.mkdir(parents=True)
    with open(folder / "runs.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["swimmer", "seed", "success_rate", "exit", "collision", "timeout", "training_episodes",
                    "transitions"])
        w.writerows([swimmer, i, s, 1 - s - timeouts, 0, timeouts, 1000, 1000 * (length + i)]
                    for i, s in enumerate(successes))
        w.writerow(["velocity", 0, 1.0, 0, 0, 0, 1000, 9999])  # another swimmer's row is not read
    with open(folder / "periodic_evaluations.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["run", "training_episode", "eval_success_rate"])
        for i, s in enumerate(successes):
            w.writerows([[f"{swimmer}_seed{i}", 2000, s / 2], [f"{swimmer}_seed{i}", 4000, s]])


def test_the_table_compares_with_the_baseline_in_its_std(tmp_path):
    _study(tmp_path / "study_published", "flow_blind", [0.10, 0.20, 0.30])
    _study(tmp_path / "ablations" / "flow_blind_paper", "flow_blind", [0.40, 0.40, 0.40], timeouts=0.25, length=300)
    row = compare(ABLATIONS["flow_blind_paper"], tmp_path / "ablations" / "flow_blind_paper",
                  tmp_path / "study_published")
    # how the episodes end: the final evaluations' exits and timeouts, the training episodes' mean length
    assert row["exit_percent"] == pytest.approx(35.0) and row["timeout_percent"] == pytest.approx(25.0)
    assert row["training_episode_length"] == pytest.approx(301.0)  # 300, 301, 302 steps for seeds 0-2
    assert row["baseline_timeout_percent"] == 0.0 and row["baseline_training_episode_length"] == pytest.approx(51.0)
    assert row["baseline_mean_percent"] == pytest.approx(20.0) and row["baseline_std_percent"] == pytest.approx(10.0)
    assert row["success_mean_percent"] == pytest.approx(40.0)
    assert row["difference_in_baseline_std"] == pytest.approx(2.0)
    # against the published flow-blind 39.4 ± 5.8 %: 40 % is +0.1 published std and closes 103 % of the 19.4-point gap
    assert row["published_mean_percent"] == pytest.approx(39.4)
    assert row["difference_in_published_std"] == pytest.approx(0.6 / 5.8)
    assert row["gap_share"] == pytest.approx(20.0 / 19.4)
    done = _recipe("table", "--results", str(tmp_path))
    assert done.returncode == 0, done.stderr[-2000:]
    assert "| flow_blind_paper |" in done.stdout and "| +2.0 | +0.1 | +103 % |" in done.stdout
    assert "| 35 / 25 % | 301 |" in done.stdout
    out = tmp_path / "ablations"
    rows = list(csv.DictReader(open(out / "ablations.csv")))
    assert [r["name"] for r in rows] == ["flow_blind_paper"]  # only the finished ablation
    assert float(rows[0]["gap_share"]) == pytest.approx(20.0 / 19.4)
    table = json.loads((out / "summary.json").read_text())
    assert table["rows"][0]["runs"] == 3 and table["provenance"]["argv"][:2] == ["recipes/ablations.py", "table"]
    assert (out / "figures" / "ablation_curves.png").stat().st_size > 10_000


def test_a_baseline_within_two_published_std_has_no_gap_to_share(tmp_path):
    for folder, successes in ((tmp_path / "study_published", [0.992, 0.999]), (tmp_path / "ablation", [0.95, 0.94])):
        folder.mkdir()
        (folder / "runs.csv").write_text("swimmer,seed,success_rate\n" +
                                         "".join(f"velocity,{i},{s}\n" for i, s in enumerate(successes)))
    row = compare(ABLATIONS["velocity_gamma1"], tmp_path / "ablation", tmp_path / "study_published")
    assert row["gap_share"] is None  # 99.55 ± 0.49 % against the published 99.9 ± 0.1 %: inside our own spread
    assert row["difference_in_published_std"] == pytest.approx((94.5 - 99.9) / 0.1)


def test_each_ablation_is_a_reproduce_command():
    a = ABLATIONS["vorticity_40k"]
    assert a.command(Path("x")) == ["--task", "published", "--swimmers", "vorticity", "--seeds", "5", "--out", "x",
                                    "--episodes", "40000"]
    assert all(a.seeds == 5 for a in ABLATIONS.values())
    assert _recipe("table", "--results", "/nonexistent").returncode == 1


def test_an_evaluation_only_ablation_reevaluates_the_baselines_policies(tmp_path):
    """`velocity_arrival_segment` trains nothing: the baseline study's velocity policies on the changed task, one
    runs.csv row per policy, on the study's own episodes (segment arrival can only add arrivals)."""
    import torch

    from envs.navigation import task_preset
    from navrl.experiment.export import export_policy
    from navrl.studies.ablations import evaluate_ablation
    from navrl.studies.study import evaluate_policy_file
    from navrl.vracer.networks import make_actor_critic

    torch.manual_seed(0)
    base = tmp_path / "study_published"
    for seed in (0, 1):
        export_policy(base / "policies" / f"velocity_seed{seed}.pt", make_actor_critic(4, 1).net, {}, "velocity",
                      task_preset("published"))
    a = ABLATIONS["velocity_arrival_segment"]
    rows = evaluate_ablation(a, base, tmp_path / "out", episodes=64)
    assert [r["seed"] for r in rows] == [0, 1] and all(r["episodes"] == 64 for r in rows)
    on_baseline = evaluate_policy_file(base / "policies" / "velocity_seed0.pt", 64, task_preset("published"))
    assert rows[0]["success_rate"] >= on_baseline.success_rate
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["task"]["arrival"] == "segment"
    with pytest.raises(ValueError, match="training ablation"):
        evaluate_ablation(ABLATIONS["vorticity_40k"], base, tmp_path / "x")


def test_peak_drop_measures_the_fall_from_the_best_evaluation():
    from navrl.studies.ablations import peak_drop

    assert peak_drop({"a": [(2000, 0.168), (4000, 0.078)], "b": [(2000, 0.1), (4000, 0.2)]}) == pytest.approx(4.5)
    assert peak_drop({}) is None


def test_a_flow_ablation_trains_and_evaluates_on_its_own_wake(tmp_path):
    """`flow_blind_tall_domain` names its wake for reproduce.py; its evaluation-only twin swims the baseline's
    policies through that wake. With the shipped wake copied to where the tall wake would be, nothing is generated
    and the result equals the baseline's own evaluation episode for episode."""
    import shutil

    import h5py
    import torch

    from envs.flow.field import default_dataset_path
    from envs.navigation import task_preset
    from navrl.experiment.export import export_policy
    from navrl.studies.ablations import evaluate_ablation
    from navrl.studies.study import evaluate_policy_file
    from navrl.vracer.networks import make_actor_critic

    a = ABLATIONS["flow_blind_tall_domain"]
    wake = tmp_path / "wakes" / "cylinder_re400_n32_d-8_22_16.h5"
    assert a.trains and a.command(Path("x"))[-2:] == ["--flow", "cylinder_re400_n32_d-8_22_16"]  # by its name
    assert a.flow_path(tmp_path / "wakes") == wake
    wake.parent.mkdir(parents=True)
    shutil.copy(default_dataset_path(), wake)
    with h5py.File(wake, "r+") as f:  # the shipped wake's data, its attributes saying what the tall one's say
        f.attrs["domain"] = [-8.0, 22.0, -16.0, 16.0]
    torch.manual_seed(0)
    base = tmp_path / "study_published"
    export_policy(base / "policies" / "flow_blind_seed0.pt", make_actor_critic(2, 1).net, {}, "flow_blind",
                  task_preset("published"))
    twin = ABLATIONS["flow_blind_tall_domain_unchanged"]
    assert not twin.trains and {f"{s}_tall_domain_unchanged" for s in ("vorticity", "velocity")} <= set(ABLATIONS)
    rows = evaluate_ablation(twin, base, tmp_path / "out", episodes=64, data_dir=tmp_path / "wakes")
    same = evaluate_policy_file(base / "policies" / "flow_blind_seed0.pt", 64, task_preset("published"))
    assert rows[0]["success_rate"] == same.success_rate and rows[0]["timeout"] == same.failure_breakdown()["timeout"]
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["task"]["flow"] == "cylinder_re400_n32_d-8_22_16" and str(wake) not in json.dumps(summary)


def test_the_area_and_wake_ablations_name_their_area_window_and_wakes(tmp_path, monkeypatch):
    """Issue 29's rows: the large area trains with `--area` on a wake stored over it (its window in the
    generating command), the Re = 100 / 200 rows on the family's wakes."""
    import envs.flow.wakes as wakes
    import navrl.studies.reynolds as reynolds
    from navrl.experiment.config import VRACERConfig, task_of
    from navrl.studies.study import parse_overrides

    a = ABLATIONS["flow_blind_large_area"]
    cmd = a.command(tmp_path / "out")
    area = parse_overrides([cmd[cmd.index("--set") + 1]])["area"]
    assert area == (-2.0, 28.0, -10.0, 10.0)
    assert task_of(VRACERConfig(task="published", area=area)).area == area
    assert cmd[cmd.index("--flow") + 1] == "cylinder_re400_n32_d-16_36_16_w-2.5_28.5_-10.5_10.5"
    calls = []

    def solver(cmd, **kw):  # the generation's command, its wake written where it asked
        calls.append(cmd)
        out = Path(cmd[cmd.index("--out") + 1])
        out.write_bytes(b"")
        return subprocess.CompletedProcess(cmd, 0, stdout="{}")

    monkeypatch.setattr(wakes, "_run_solver", solver)
    monkeypatch.setattr(wakes, "wake_checksum", lambda path: "0" * 64)
    monkeypatch.setenv("NAVRL_GENERATE_WAKES", "1")
    assert a.flow_path(tmp_path, generate=True) == tmp_path / f"{a.wake_name}.h5"
    assert calls[0][calls[0].index("--domain"):calls[0].index("--out")] == [
        "--domain", "-16", "36", "16", "--window", "-2.5", "28.5", "-10.5", "10.5"]
    window = a.wake_window
    assert window[0] < area[0] and window[1] > area[1] and window[2] < area[2] and window[3] > area[3]
    for re in (100, 200):
        for swimmer in ("flow_blind", "vorticity"):
            b = ABLATIONS[f"{swimmer}_re{re}"]
            assert b.swimmer == swimmer and b.wake == (float(re), 32, reynolds.FAMILY_DOMAIN) and b.trains


def test_a_run_area_is_checked():
    from navrl.experiment.config import VRACERConfig, parse_args, task_of

    cfg = parse_args(VRACERConfig(), ["--area", "-2", "28", "-10", "10", "--task", "published"])
    assert cfg.area == (-2.0, 28.0, -10.0, 10.0) and task_of(cfg).area == cfg.area
    assert task_of(VRACERConfig(task="published")).area == (-2.0, 14.0, -6.0, 6.0)
    with pytest.raises(ValueError, match="x_min x_max y_min y_max"):
        task_of(VRACERConfig(area=(0.0, 1.0)))


def _naive(folder: Path, rate: float) -> None:
    (folder / "summary.json").write_text(json.dumps({"naive": {"success_rate": rate}}))


def test_the_wake_share_gathers_each_swimmer_on_each_wake(tmp_path):
    """Success against Re from the study (Re = 400), the Re = 100 ablation and the Reynolds family's velocity table;
    the Re = 400 policies' own row comes from the study, not again from the family's table."""
    _study(tmp_path / "study_published", "flow_blind", [0.10, 0.30])
    _naive(tmp_path / "study_published", 0.004)
    _study(tmp_path / "ablations" / "flow_blind_re100", "flow_blind", [0.50, 0.70])
    _naive(tmp_path / "ablations" / "flow_blind_re100", 0.02)
    family = tmp_path / "reynolds" / "family"
    family.mkdir(parents=True)
    with open(family / "success_vs_re.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["swimmer", "seed", "trained_on_re", "re", "success_percent", "episodes", "flow"])
        w.writerows([["velocity", 0, "400", 100.0, 30.0, 2500, "a"], ["velocity", 1, "400", 100.0, 40.0, 2500, "a"],
                     ["velocity", 0, "400", 400.0, 99.0, 2500, "b"],  # the study's own row: read from the study
                     ["velocity", 0, "400", 1000.0, 99.0, 2500, "c"],  # not a wake of the table
                     ["velocity", 0, "100+200+400", 100.0, 90.0, 2500, "a"]])
    rows = {(r["swimmer"], r["trained_on"], r["re"]): r for r in wake_share(tmp_path)}
    assert rows[("flow_blind", "same", 100.0)]["success_mean_percent"] == pytest.approx(60.0)
    assert rows[("flow_blind", "same", 400.0)]["per_seed_percent"] == pytest.approx([10.0, 30.0])
    assert rows[("naive", "none", 100.0)]["success_mean_percent"] == pytest.approx(2.0)
    assert rows[("naive", "none", 400.0)]["success_mean_percent"] == pytest.approx(0.4)
    assert rows[("velocity", "400", 100.0)]["success_mean_percent"] == pytest.approx(35.0)
    assert rows[("velocity", "same", 400.0)]["success_mean_percent"] == pytest.approx(100.0)  # the study's row
    assert ("velocity", "400", 400.0) not in rows and ("velocity", "400", 1000.0) not in rows
    assert rows[("velocity", "100+200+400", 100.0)]["runs"] == 1
    done = _recipe("wakes", "--results", str(tmp_path))
    assert done.returncode == 0, done.stderr[-2000:]
    # a row trained on its own wake with fewer than five seeds says how many (this one has two)
    line = "| flow-blind | trained on the wake it swims | 60.0 ± 14.1 % (2 seeds) |  | 20.0 ± 14.1 % | 39.4 ± 5.8 % |"
    assert line in done.stdout
    table = list(csv.DictReader(open(tmp_path / "ablations" / "wake_share.csv")))
    assert len(table) == len(rows)
    assert (tmp_path / "ablations" / "figures" / "wake_share.png").stat().st_size > 10_000


def test_the_wake_share_says_when_nothing_is_there_yet(tmp_path):
    _study(tmp_path / "study_published", "flow_blind", [0.10, 0.30])
    done = _recipe("wakes", "--results", str(tmp_path))
    assert done.returncode == 1 and "flow_blind_re100" in done.stdout


def test_a_flow_ablation_generates_its_wake_with_the_threads_asked_for(monkeypatch):
    """`run NAME --wake-threads N` hands N to the wake's solver, then runs the ablation's reproduce.py command with
    the arguments after `--`; N < 1 is refused before anything runs."""
    from script_modules import load_script  # tests/ is on sys.path (pytest prepends it)

    from navrl.studies.ablations import Ablation

    recipe = load_script("recipes/ablations.py", "ablations_recipe")
    calls = []
    monkeypatch.setattr(Ablation, "flow_path", lambda self, data_dir, generate=False, threads=1:
                        calls.append(("wake", self.name, generate, threads)) or Path("w.h5"))
    monkeypatch.setattr(recipe, "run_child", lambda cmd, **kw: calls.append(("train", cmd, kw)) or 0)
    assert recipe.main(["run", "vorticity_re100", "--wake-threads", "2", "--", "--seeds", "3"]) == 0
    assert calls[0] == ("wake", "vorticity_re100", True, 2)  # generated first (the command then names it)
    _, cmd, kw = calls[-1]
    assert cmd[-2:] == ["--seeds", "3"] and kw["cwd"] == ROOT  # from the root, so that its records are relative
    assert cmd[1] == "recipes/reproduce.py" and cmd[cmd.index("--out") + 1] == "results/ablations/vorticity_re100"
    assert cmd[cmd.index("--flow") + 1] == "cylinder_re100_n32_d-16_22_16"
    calls.clear()
    with pytest.raises(SystemExit):
        recipe.main(["run", "vorticity_re100", "--wake-threads", "0"])
    assert calls == []


def test_status_says_where_an_ablation_trained_over_sittings_stands(tmp_path):
    import torch

    from navrl.experiment.checkpoint import save_checkpoint

    a = ABLATIONS["flow_blind_large_area"]
    runs = tmp_path / "results" / "ablations" / a.name / "runs"
    for seed in (0, 1):
        (runs / f"flow_blind_seed{seed}").mkdir(parents=True)
        (runs / f"flow_blind_seed{seed}" / "config.json").write_text(json.dumps({"episodes": 100}))
    (runs / "flow_blind_seed0" / "summary.json").write_text(json.dumps({"episodes": 100}))
    save_checkpoint(runs / "flow_blind_seed1" / "checkpoint.pt", {"record": {"returns": torch.zeros(40)}},
                    kind="training")
    wake = a.flow_path(tmp_path / "wakes")
    wake.parent.mkdir(parents=True)
    torch.save({"format": "navrl-cfd-checkpoint", "phase": "spinup",
                "forces": torch.tensor([[0.5, 0.0, 0.0], [12.5, 0.0, 0.0]], dtype=torch.float64)},
               wake.with_suffix(".ckpt"))
    args = ("status", "--results", str(tmp_path / "results"), "--wakes", str(tmp_path / "wakes"))
    done = _recipe(*args)
    assert done.returncode == 0, done.stderr[-2000:]
    assert ("flow_blind_large_area: not landed; wake spinup at t = 12.5 D/U∞; seed 0: finished; "
            "seed 1: 40 episodes of 100; seed 2: not started") in done.stdout
    assert "vorticity_re100" not in done.stdout  # not begun: left out unless named
    # seed 1's periodic evaluations, as a run logs them: the last one up to its checkpoint is said (the one at 60
    # was logged after the checkpoint of 40 episodes and is purged on resume); the row landed at seed 0 is still
    # listed while seed 1 trains
    from torch.utils.tensorboard import SummaryWriter

    with SummaryWriter(str(runs / "tensorboard" / "flow_blind_seed1")) as tb:
        for step, success, timeouts in ((20, 0.25, 0.5), (60, 0.9, 0.0)):
            tb.add_scalar("eval/success_rate", success, step)
            tb.add_scalar("eval/outcome_timeout", timeouts, step)
    (runs.parent / "runs.csv").write_text("swimmer,seed,success_rate\nflow_blind,0,0.1\n")
    said = _recipe(*args).stdout
    assert ("flow_blind_large_area: landed (seeds 0); wake spinup at t = 12.5 D/U∞; seed 0: finished; "
            "seed 1: 40 episodes of 100, last evaluated at 20: 25.0 % success, 50.0 % timeouts; seed 2: not started"
            ) in said, said
    (runs / "flow_blind_seed1" / "summary.json").write_text(json.dumps({"episodes": 100}))
    assert "flow_blind_large_area: landed (seeds 0); wake spinup at t = 12.5 D/U∞; seed 0: finished; seed 1: " \
           "finished" in _recipe(*args).stdout, "finished but not landed: still listed"
    (runs.parent / "runs.csv").write_text("swimmer,seed,success_rate\nflow_blind,0,0.1\nflow_blind,1,0.1\n")
    assert "flow_blind_large_area" not in _recipe(*args).stdout, "every seed begun landed: left out"
    # a later sitting on a new machine: seed 0's folder gone (landed), seed 1 restored from the committed outputs by
    # a resumed study, seed 2 training
    import shutil

    from navrl.experiment.export import RESTORED

    shutil.rmtree(runs / "flow_blind_seed0")
    (runs / "flow_blind_seed1" / RESTORED).write_bytes(b"")
    (runs / "flow_blind_seed2").mkdir()
    save_checkpoint(runs / "flow_blind_seed2" / "checkpoint.pt", {"record": {"returns": torch.zeros(7)}},
                    kind="training")
    assert ("flow_blind_large_area: landed (seeds 0, 1); wake spinup at t = 12.5 D/U∞; seed 0: landed; "
            "seed 1: finished (restored from its committed outputs); seed 2: 7 episodes") in _recipe(*args).stdout
    (runs.parent / "runs.csv").unlink()
    wake.write_bytes(b"")  # the wake file written: the checkpoint no longer matters
    assert "wake ready" in _recipe(*args).stdout
    assert "seed 0: not started" in _recipe(*args, "vorticity_re100").stdout
    assert _recipe(*args, "no_such_ablation").returncode == 2
