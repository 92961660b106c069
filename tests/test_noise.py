"""Sensor noise relative to each flow channel's scale, and the noise sweep over trained policies."""

from __future__ import annotations

import pytest
import torch

from envs.navigation import NavigationEnv
from envs.navigation.flows import channel_scales
from envs.navigation.sensors import FlowProbe, RelativePosition, scaled_noise
from navrl.experiment.export import export_policy
from navrl.studies.noise import monotone, noise_sweep, summarize_sweep
from navrl.vracer.networks import make_actor_critic


def test_relative_noise_has_each_channels_std_and_leaves_the_position_exact():
    env = NavigationEnv(4096, sensors="velocity_vorticity", task="published", relative_noise=0.2, seed=0)
    scales = channel_scales(env.flow, env.config.area)
    assert scales["u"] == scales["v"] == 1.0 and 0.3 < scales["omega"] < 3.0  # U∞; RMS ω over the task's area
    # the RMS over the area's stored nodes, recomputed independently
    x, y = env.flow.x_grid(), env.flow.y_grid()
    x0, x1, y0, y1 = env.config.area
    inside = env.flow.data[:, (y >= y0) & (y <= y1)][:, :, (x >= x0) & (x <= x1), env.flow.channel_index("omega")]
    assert scales["omega"] == pytest.approx(float(inside.double().pow(2).mean().sqrt()), rel=1e-9)
    td = env.reset()
    exact = torch.cat([td["target"] - td["position"], env.swimmers.samples[:, [0, 1, 2]]], dim=-1)
    diff = td["observation"] - exact
    assert diff[:, :2].abs().max() == 0
    for col, c in ((2, "u"), (3, "v"), (4, "omega")):
        assert diff[:, col].std().item() == pytest.approx(0.2 * scales[c], rel=0.06)
    with pytest.raises(ValueError, match="not both"):
        NavigationEnv(2, sensors="velocity", sensor_noise=0.1, relative_noise=0.1)


def test_scaled_noise_rules():
    sensors = scaled_noise([RelativePosition(), FlowProbe(("u", "omega"))], 0.1, {"u": 2.0, "omega": 5.0})
    assert sensors[0].noise == 0.0 and sensors[1].noise == pytest.approx((0.2, 0.5))
    with pytest.raises(KeyError, match="no noise scale"):
        scaled_noise([FlowProbe(("p",))], 0.1, {"u": 1.0})
    with pytest.raises(ValueError, match="non-negative"):
        scaled_noise([FlowProbe(("u",))], -1.0, {"u": 1.0})
    with pytest.raises(ValueError, match="one per output"):
        FlowProbe(("u", "v")).with_noise((0.1,))


def test_monotone_allows_binomial_wobble_only():
    assert monotone([(0.0, 0.9), (0.1, 0.8), (0.2, 0.801)], episodes=10_000)
    assert not monotone([(0.0, 0.5), (0.1, 0.6)], episodes=10_000)


def test_noise_sweep_same_episodes_every_level(tmp_path):
    torch.manual_seed(0)
    paths = []
    for sensors, obs_dim in (("velocity", 4), ("flow_blind", 2)):
        ac = make_actor_critic(obs_dim, 1)
        env = NavigationEnv(1, sensors=sensors, task="published")
        paths.append(export_policy(tmp_path / f"{sensors}_seed3.pt", ac.net, {},
                                   sensors, env.config))
    rows = noise_sweep(paths, (0.0, 0.5), episodes=64, progress=False)
    assert [(r["swimmer"], r["seed"], r["sigma"]) for r in rows] == [
        ("velocity", "3", 0.0), ("velocity", "3", 0.5), ("flow_blind", "3", 0.0), ("flow_blind", "3", 0.5)]
    assert rows[1]["noise_std"] == {"u": 0.5, "v": 0.5} and rows[2]["noise_free_sensors"]
    assert rows[2]["success_rate"] == rows[3]["success_rate"]
    summary = summarize_sweep(rows)
    assert {(s["swimmer"], s["sigma"]) for s in summary} == {("velocity", 0.0), ("velocity", 0.5),
                                                              ("flow_blind", 0.0), ("flow_blind", 0.5)}


def test_the_sweep_reads_its_cache_back(tmp_path):
    torch.manual_seed(0)
    env = NavigationEnv(1, sensors="velocity", task="published")
    path = export_policy(tmp_path / "velocity_seed0.pt", make_actor_critic(4, 1).net, {}, "velocity", env.config)
    first = noise_sweep([path], (0.0, 0.1), episodes=32, progress=False, cache=tmp_path / "cache")
    assert len(list((tmp_path / "cache").glob("*.json"))) == 2
    for f in (tmp_path / "cache").glob("*sigma0.1_*.json"):  # a cached row is read, not measured again
        f.write_text(f.read_text().replace('"success_rate": ', '"success_rate": 0.0, "was": '))
    again = noise_sweep([path], (0.0, 0.1), episodes=32, progress=False, cache=tmp_path / "cache")
    assert not first[0]["from_cache"] and again[0]["from_cache"]
    assert {**again[0], "from_cache": False} == first[0] and again[1]["success_rate"] == 0.0


def test_training_with_noise_builds_noisy_collection_envs():
    import dataclasses

    from navrl.experiment.config import VRACERConfig, parse_args, task_of
    from navrl.experiment.factories import make_env

    cfg = parse_args(VRACERConfig(), ["--sensor-noise", "0.1", "--task", "published", "--sensors", "vorticity"])
    assert cfg.sensor_noise == 0.1 and task_of(cfg).success_radius == pytest.approx(1 / 6)
    env = make_env(cfg.sensors, 4, 0, task=task_of(cfg), sensor_noise=cfg.sensor_noise)
    rms = channel_scales(env.base_env.flow, env.base_env.config.area)["omega"]
    assert [s.noise for s in env.base_env.sensors[1:]] == [pytest.approx((0.1 * rms,))] * 2
    assert all(not s.noisy for s in make_env("vorticity", 4, 0, task="published").base_env.sensors)
    gyre = task_of(dataclasses.replace(cfg, task="letter", flow="double_gyre"))
    assert gyre.flow == "double_gyre" and gyre.success_radius == pytest.approx(1 / 12)  # the letter's geometry


def test_a_noise_trained_swimmer_is_kept_apart_from_an_exact_trained_one(tmp_path):
    import json

    from navrl.studies.noise import trained_noise

    torch.manual_seed(0)
    env = NavigationEnv(1, sensors="velocity", task="published")
    net = make_actor_critic(4, 1).net
    exact = export_policy(tmp_path / "exact" / "velocity_seed0.pt", net, {}, "velocity", env.config)
    noisy = export_policy(tmp_path / "noisy" / "velocity_seed0.pt", net, {}, "velocity", env.config,
                          sensor_noise=0.1)
    rows = noise_sweep([exact, noisy], (0.0, 0.2), episodes=32, progress=False, cache=tmp_path / "c")
    assert [r["trained_sigma"] for r in rows] == [0.0, 0.0, 0.1, 0.1]
    summary = summarize_sweep(rows)
    assert [(s["label"], s["sigma"]) for s in summary] == [
        ("velocity", 0.0), ("velocity", 0.2), ("velocity, trained at σ 0.1", 0.0), ("velocity, trained at σ 0.1", 0.2)]
    assert all(s["runs"] == 1 for s in summary)  # one seed each, not two seeds of one swimmer
    again = noise_sweep([exact, noisy], (0.0, 0.2), episodes=32, progress=False, cache=tmp_path / "c")
    assert [r["trained_sigma"] for r in again] == [0.0, 0.0, 0.1, 0.1]  # read back from the cache, still apart

    # a policy file from before the record existed: its study's config says how it was trained
    payload = {"sensors": "velocity"}
    study = tmp_path / "study_noise"
    (study / "policies").mkdir(parents=True)
    assert trained_noise(study / "policies" / "velocity_seed0.pt", payload) == 0.0
    (study / "summary.json").write_text(json.dumps({"study": {"config": {"sensor_noise": 0.1}}}))
    assert trained_noise(study / "policies" / "velocity_seed0.pt", payload) == 0.1
    run = tmp_path / "runs" / "velocity_seed0"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"sensor_noise": 0.05}))
    assert trained_noise(run / "policy.pt", payload) == 0.05
    assert trained_noise(run / "policy.pt", {"sensor_noise": 0.2}) == 0.2  # the file's own record comes first


def test_a_run_trained_with_noise_records_it_in_its_policy_and_checkpoint(tmp_path):
    from navrl.experiment.checkpoint import load_checkpoint
    from navrl.experiment.config import VRACERConfig
    from navrl.experiment.single_run import train
    from navrl.studies.noise import trained_noise

    cfg = VRACERConfig(sensors="velocity", task="published", sensor_noise=0.1, out_dir=str(tmp_path), episodes=24,
                        workers=0, envs_per_worker=8, frames_per_batch=64, warmup_frames=128, batch_size=32,
                        memory_size=1024, eval_every=1000, eval_episodes=8, final_eval_episodes=8,
                        checkpoint_every=1000, compile=False, progress=False)
    train(cfg)
    run = tmp_path / cfg.run_name
    for name in ("policy.pt", "checkpoint.pt"):
        assert load_checkpoint(run / name)["policy"]["sensor_noise"] == 0.1, name
    payload = load_checkpoint(run / "policy.pt")["policy"]
    assert trained_noise(run / "policy.pt", payload) == 0.1


def test_fix_noise_perturbs_every_position_fix_and_no_flow_sensor():
    from envs.navigation import fix_noise
    from envs.navigation.sensors import PreviousFix

    sensors = fix_noise([RelativePosition(), PreviousFix(), FlowProbe(("u", "v"))], 0.05)
    assert sensors[0].noise == 0.05 and sensors[1].noise == (0.05, 0.05, 0.0, 0.0) and sensors[2].noise == 0.0
    with pytest.raises(ValueError, match="non-negative"):
        fix_noise([RelativePosition()], -0.1)


def test_a_sweep_on_the_fixes_reaches_the_flow_blind_swimmer_and_the_flow_sweep_does_not():
    """Position-fix noise changes what every swimmer senses, the flow-blind one's Δx, Δy too (its row is measured,
    not repeated), in D (``noise_std`` says {"fix": σ}); the flow sweep leaves the flow-blind swimmer exact."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "results/study_published/policies/flow_blind_seed0.pt"  # ~22 %
    fixes = noise_sweep([path], (0.0, 2.0), episodes=256, progress=False, on="fixes")
    flow = noise_sweep([path], (0.0, 2.0), episodes=256, progress=False)
    assert fixes[1]["noise_std"] == {"fix": 2.0} and not fixes[1]["noise_free_sensors"]
    assert fixes[1]["noise_on"] == "fixes" and flow[1]["noise_free_sensors"]
    assert flow[0]["outcomes"] == flow[1]["outcomes"] == fixes[0]["outcomes"]
    assert fixes[1]["outcomes"] != fixes[0]["outcomes"]  # noise of 2 D on Δx, Δy changes where episodes end
    with pytest.raises(ValueError, match="on must be one of"):
        noise_sweep([path], (0.0,), episodes=8, progress=False, on="heading")
