"""Evaluation of policies on fixed episode sets, the naive baseline, and the pictures."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from envs.navigation import NavigationEnv
from envs.navigation.render import animate_rollout, plot_trajectories
from navrl.experiment.evaluation import evaluate
from navrl.experiment.policies import naive_policy


def test_naive_policy_points_at_the_target():
    from tensordict import TensorDict

    td = TensorDict(
        {"position": torch.tensor([[0.0, 0.0], [1.0, 1.0]]), "target": torch.tensor([[0.0, 2.0], [0.0, 1.0]])}, [2]
    )
    out = naive_policy()(td)
    torch.testing.assert_close(out["action"].flatten(), torch.tensor([np.pi / 2, np.pi]))


def test_evaluation_is_reproducible_and_complete():
    env = NavigationEnv(50, sensors="flow_blind")
    a = evaluate(env, naive_policy(), 120, seed=5, keep_trajectories=7)
    b = evaluate(env, naive_policy(), 120, seed=5, keep_trajectories=7)
    assert a.episodes == 120
    torch.testing.assert_close(a.trip_time, b.trip_time)
    torch.testing.assert_close(a.start, b.start)
    outcomes = a.failure_breakdown()
    assert sum(outcomes.values()) == pytest.approx(1.0)
    assert a.trajectories.shape[1] == 7
    # every kept path starts at its start point and ends where the episode ended
    torch.testing.assert_close(a.trajectories[0], a.start[:7])
    steps = (a.trip_time[:7] / 0.3).round().long()
    for i in range(7):
        assert torch.isfinite(a.trajectories[: steps[i] + 1, i]).all()
        assert torch.isnan(a.trajectories[steps[i] + 1 :, i]).all()
    json.dumps(a.summary())
    other = evaluate(env, naive_policy(), 120, seed=6)
    assert not torch.equal(other.start, a.start)


def test_pictures_are_written(tmp_path):
    env = NavigationEnv(6, sensors="flow_blind")
    res = evaluate(env, naive_policy(), 6, seed=0, keep_trajectories=6)
    fig = plot_trajectories(env.flow, res.trajectories.numpy(), res.success.numpy(), res.target.numpy())
    fig.savefig(tmp_path / "paths.png")
    assert (tmp_path / "paths.png").stat().st_size > 10_000
    short = res.trajectories[:12].numpy()
    gif = animate_rollout(env.flow, short, res.success.numpy(), res.target.numpy(), 0.0, tmp_path / "a.gif")
    assert gif.stat().st_size > 10_000
    with pytest.raises(ValueError, match="unsupported"):
        animate_rollout(env.flow, short, res.success.numpy(), res.target.numpy(), 0.0, tmp_path / "a.avi")


class _ConstantHeading(torch.nn.Module):
    def __init__(self, theta: float):
        super().__init__()
        self.theta = theta

    def forward(self, position: torch.Tensor) -> torch.Tensor:
        return torch.full_like(position[..., :1], self.theta)


def test_exit_side_names_the_edge_beyond_which_an_end_lies():
    from navrl.experiment.evaluation import EXIT_SIDES, exit_side

    area = (-2.0, 14.0, -6.0, 6.0)
    ends = torch.tensor([[-2.1, 0.0], [14.2, 3.0], [5.0, -6.05], [5.0, 6.3], [5.0, 0.0], [14.1, 6.5], [-2.4, -6.1]])
    names = ["none", *EXIT_SIDES]
    got = [names[i] for i in exit_side(ends, area).tolist()]
    # a corner counts for the edge overshot farthest
    assert got == ["upstream", "downstream", "bottom", "top", "none", "top", "upstream"]


@pytest.mark.parametrize("theta, edge", [(np.pi / 2, "top"), (-np.pi / 2, "bottom"), (0.0, "downstream")])
def test_evaluation_records_which_edge_each_exit_crosses_and_where(theta, edge):
    """Swimmers that head one way at 3 U∞ (faster than the flow) leave through that edge; the edges' shares add up
    to the exit share, and the crossings lie along the edge."""
    from tensordict.nn import TensorDictModule

    from navrl.experiment.evaluation import EXIT_SIDES

    env = NavigationEnv(64, sensors="flow_blind", task="published", swim_speed=3.0)
    policy = TensorDictModule(_ConstantHeading(theta), in_keys=["position"], out_keys=["action"])
    res = evaluate(env, policy, 64, seed=3, keep_trajectories=0)
    shares = res.end_breakdown()
    assert sum(shares.values()) == pytest.approx(res.failure_breakdown()["exit"])
    assert shares[f"exit_{edge}"] > 0.9
    ends = res.ends()
    assert set(ends) == {*(f"exit_{name}" for name in EXIT_SIDES), "timeout"}
    lo, mid, hi = ends[f"exit_{edge}"]["along_edge_p10_p50_p90"]
    x0, x1, y0, y1 = env.config.area
    bounds = (y0, y1) if edge in ("upstream", "downstream") else (x0, x1)
    assert bounds[0] <= lo <= mid <= hi <= bounds[1] + 0.5
    summary = res.summary()
    assert summary["ends"] == ends and summary["area"] == list(env.config.area)
    json.dumps(summary)


def test_timeouts_are_located_by_their_loop():
    """A swimmer that holds station against the free stream times out; its loop centre is where it hovers."""
    from tensordict.nn import TensorDictModule

    from envs.navigation import TIMEOUT

    env = NavigationEnv(32, sensors="flow_blind", task="published", swim_speed=1.0)
    policy = TensorDictModule(_ConstantHeading(np.pi), in_keys=["position"], out_keys=["action"])
    res = evaluate(env, policy, 32, seed=4, keep_trajectories=0)
    timed_out = res.failure == TIMEOUT
    assert timed_out.any()
    ends = res.ends()["timeout"]
    assert ends["fraction"] == pytest.approx(float(timed_out.float().mean()))
    torch.testing.assert_close(res.loop_centre[timed_out], res.end_position[timed_out], atol=1.0, rtol=0)


def test_the_episodes_depend_only_on_the_seed_and_the_count():
    """Whatever batch the env was built with, an evaluation of E episodes runs the same E episodes (in batches of
    min(E, 2,500)): the common evaluation episodes are a seed and a count."""
    policy = naive_policy()
    ref = evaluate(NavigationEnv(48, sensors="flow_blind", task="published"), policy, 48, seed=11)
    for built in (1, 7, 100):
        res = evaluate(NavigationEnv(built, sensors="flow_blind", task="published"), policy, 48, seed=11)
        assert torch.equal(res.start, ref.start) and torch.equal(res.target, ref.target)
        assert torch.equal(res.start_time, ref.start_time) and torch.equal(res.success, ref.success)
        assert torch.equal(res.failure, ref.failure)


def _evaluate_recipe():
    """`recipes/evaluate.py` as a module (recipes are scripts, not a package)."""
    from script_modules import load_script  # tests/ is on sys.path (pytest prepends it)

    return load_script("recipes/evaluate.py", "evaluate_recipe")


def test_the_evaluate_recipe_writes_json_and_png_beside_the_policy(tmp_path, capsys, monkeypatch):
    """What the README promises: `evaluate.py POLICY` writes `<stem>_evaluation.json` and `<stem>_trajectories.png`
    next to the policy and says where; `--out` moves both, `--no-write` writes neither, an unwritable folder is
    evaluated all the same with a word on `--out`."""
    from navrl.experiment.export import export_policy
    from navrl.vracer.networks import make_actor_critic

    recipe = _evaluate_recipe()
    torch.manual_seed(0)
    run = tmp_path / "run"
    policy = export_policy(run / "policy.pt", make_actor_critic(4, 1).net, {}, "velocity",
                           NavigationEnv(1, sensors="velocity", task="published").config)
    assert recipe.main([str(policy), "--episodes", "12"]) == 0
    printed = capsys.readouterr().out
    summary_path, figure_path = run / "policy_evaluation.json", run / "policy_trajectories.png"
    assert f"summary: {summary_path}" in printed and f"figure: {figure_path}" in printed
    summary = json.loads(summary_path.read_text())
    assert summary["episodes"] == 12 and summary["task"]["name"] == "published"
    assert summary["provenance"]["argv"][:2] == ["recipes/evaluate.py", "<elsewhere>/policy.pt"]  # outside the checkout
    assert figure_path.stat().st_size > 10_000

    assert recipe.main([str(policy), "--episodes", "12", "--out", str(tmp_path / "elsewhere")]) == 0
    assert sorted(p.name for p in (tmp_path / "elsewhere").iterdir()) == ["policy_evaluation.json",
                                                                          "policy_trajectories.png"]
    for path in (summary_path, figure_path):
        path.unlink()
    assert recipe.main([str(policy), "--episodes", "12", "--no-write"]) == 0
    assert sorted(p.name for p in run.iterdir()) == ["policy.pt"]
    capsys.readouterr()
    monkeypatch.setattr(recipe.os, "access", lambda *args: False)  # a read-only folder (root may write anywhere)
    assert recipe.main([str(policy), "--episodes", "12"]) == 0
    assert f"no files written: {run} is not writable; pass --out DIR" in capsys.readouterr().out
    assert sorted(p.name for p in run.iterdir()) == ["policy.pt"]
