"""Where a study's failures end: every committed policy re-evaluated on the common episodes, exits by edge.

    python recipes/episode_ends.py results/study_published          # -> episode_ends.json, runs.csv, figure
    python recipes/episode_ends.py results/ablations/flow_blind_gamma1 --figure-only

For each `<study>/policies/<swimmer>_seed<k>.pt` this evaluates the policy on its own task's common evaluation
episodes (the seed and count of the study's final evaluation, so the same episodes), checks that the success rate
is the one `runs.csv` recorded (to one point: on another CPU a few episodes near a threshold end otherwise, see
`SUCCESS_AGREEMENT`), and writes:

* `<study>/episode_ends.json`: per run, which edge each exit crossed and where along it, and where timed-out
  swimmers loop (`EvaluationResult.ends`);
* the `exit_upstream`, `exit_downstream`, `exit_bottom` and `exit_top` columns of `<study>/runs.csv` (fractions
  of all episodes), added or refreshed; they sum to the re-evaluation's exit share, which may differ from the
  recorded `exit` column by the few episodes that end otherwise on this CPU (`episode_ends.json` has both);
* `<study>/figures/episode_ends.png`: the end points over the flow, one panel per swimmer.

A new study writes the columns and the figure itself (`recipes/reproduce.py`); this recipe brings older studies,
whose policies are committed, up to date.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

from tqdm import tqdm

from navrl.experiment.config import EVAL_SEED
from navrl.experiment.evaluation import EXIT_SIDES, evaluate, evaluation_swimmers
from navrl.experiment.export import env_for, load_policy
from navrl.experiment.provenance import provenance
from navrl.studies.figures import fig_episode_ends
from navrl.studies.published_results import SWIMMERS

#: how far a re-evaluated success rate may differ from the recorded one. The same policy on the same episodes, but
#: on another CPU the float kernels differ in the last bits, and a few episodes near a threshold (the time limit,
#: an edge) end otherwise: re-evaluating results/study_published on an AMD EPYC moved 0–6 of 2,500 episodes per run
#: (velocity seed 1: 99.24 % against the recorded 99.48 %). One point (25 episodes) is 4× that; a different policy
#: or task misses it by far more.
SUCCESS_AGREEMENT = 0.01


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("study", type=Path, help="a study folder with policies/ and runs.csv")
    p.add_argument("--episodes", type=int, default=None,
                   help="evaluation episodes per run (default: the study's own count, else 2500)")
    p.add_argument("--figure-only", action="store_true", help="write the figure and JSON, leave runs.csv alone")
    args = p.parse_args(argv)
    origin = provenance(argv, script=__file__)  # before the study's files change
    order = {name: i for i, name in enumerate(SWIMMERS)}
    policies = sorted((args.study / "policies").glob("*_seed*.pt"),
                      key=lambda f: (order.get(f.stem.rsplit("_seed", 1)[0], len(order)), f.stem))
    if not policies:
        print(f"error: no policies in {args.study}/policies/", file=sys.stderr)
        return 2
    runs_csv = args.study / "runs.csv"
    rows = list(csv.DictReader(runs_csv.open())) if runs_csv.exists() else []
    recorded = {(r["swimmer"], int(r["seed"])): float(r["success_rate"]) for r in rows}
    summary_path = args.study / "summary.json"
    study = json.loads(summary_path.read_text()).get("study", {}) if summary_path.exists() else {}
    episodes = args.episodes or int(study.get("evaluation_episodes_per_run", 2500))

    results, ends, env = {}, {}, None
    for path in tqdm(policies, desc="evaluating", unit="policy"):
        swimmer, seed = path.stem.rsplit("_seed", 1)[0], int(path.stem.rsplit("_seed", 1)[1])
        policy, payload = load_policy(path)
        env = env_for(payload, evaluation_swimmers(episodes))
        res = evaluate(env, policy, episodes, seed=EVAL_SEED, keep_trajectories=0)
        want = recorded.get((swimmer, seed))
        if want is not None and abs(res.success_rate - want) > SUCCESS_AGREEMENT:
            print(f"error: {path} now succeeds {res.success_rate:.4f}, runs.csv recorded {want:.4f}: not the "
                  f"study's policy or task", file=sys.stderr)
            return 1
        results.setdefault(swimmer, []).append(res)
        ends[path.stem] = {"success_rate": res.success_rate, "recorded_success_rate": want,
                           "outcomes": res.failure_breakdown(), **res.ends()}
        o = res.end_breakdown()
        print(f"{path.stem:18s} success {res.success_rate:6.1%}  exits " +
              "  ".join(f"{name} {o[f'exit_{name}']:5.1%}" for name in EXIT_SIDES) +
              f"  timeout {res.failure_breakdown()['timeout']:5.1%}" +
              ("" if want is None or round((res.success_rate - want) * res.episodes) == 0 else
               f"  ({round((res.success_rate - want) * res.episodes):+d} successes against runs.csv)"))
        if rows:
            for r in rows:
                if (r["swimmer"], int(r["seed"])) == (swimmer, seed):
                    r.update({k: f"{v:.5f}" for k, v in o.items()})
    (args.study / "episode_ends.json").write_text(json.dumps(
        {"episodes_per_run": episodes, "evaluation_seed": EVAL_SEED, "runs": ends, "provenance": origin}, indent=2))
    if rows and not args.figure_only:
        fields = list(dict.fromkeys([*rows[0].keys(), *(f"exit_{name}" for name in EXIT_SIDES)]))
        with runs_csv.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=fields, restval="")
            w.writeheader()
            w.writerows(rows)
    fig = fig_episode_ends(results, env.flow, env.config)
    (args.study / "figures").mkdir(exist_ok=True)
    fig.savefig(args.study / "figures" / "episode_ends.png", dpi=110)
    print(f"wrote {args.study / 'episode_ends.json'}, {args.study / 'figures' / 'episode_ends.png'}"
          + ("" if args.figure_only or not rows else f", the exit columns of {runs_csv}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
