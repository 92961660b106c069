"""Fixed cylinder episodes, recorded as values: the record `test_flow_presets.py` compares today's env against.

Each case steers 32 swimmers by seeded random headings for 120 steps (`step_and_maybe_reset`, resets included) and
records what must agree on any CPU:

* **exactly** — the integers: every finished episode as (step, swimmer, success, failure code, step count), and the
  finished count. Outcomes are decided by comparisons far from their thresholds in these rollouts, so kernel-level
  rounding never flips one (checked: the same integers under every ATen CPU capability of an AVX-512 machine).
* **to tolerance** — the floats: per step, the mean over swimmers of the reward, of the position and of each
  observation channel, and the time. float32 rounding of one step is ~1e-7 relative; the trajectories amplify it
  (bilinear sampling of a vortical flow, 120 steps), and differences between instruction sets were measured at
  1.2e-6 of these means (the reward, ATen's default against its AVX-512 kernels). `RTOL`/`ATOL` leave two orders
  of magnitude above that and stay far below what a change to the physics moves them by.

History: until 2026-12 the record held sha256 hashes of the raw float bytes, written on one CPU; on an AMD EPYC
with AVX-512 the observation, reward and position hashes differed while every integer hash matched. This record was
written from the same env (`python tests/cylinder_episodes.py --write`), after checking that its integers reproduce
the old record's integer hashes (`--check-legacy`), so the outcomes are those of the env before the task took its
flow as a parameter (commit 63390f3).
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import torch

RECORD = Path(__file__).parent / "data" / "cylinder_episodes.json"
CASES = [("letter", "velocity"), ("letter", "vorticity"), ("published", "velocity"), ("published", "flow_blind")]
#: the old record's integer keys (their hashes are kept in the record as `legacy_integer_hashes`)
INTEGER_KEYS = ("done", "success", "failure", "step_count")
#: float tolerance of the per-step means (see the module docstring): |a − b| ≤ ATOL + RTOL·|b|
RTOL, ATOL = 1e-4, 1e-5


def rollout(task: str, sensors: str, n: int = 32, steps: int = 120, seed: int = 7) -> dict:
    """The case's record: integers (episodes, finished count) and per-step float means (see the module docstring);
    also the sha256 of the integer keys' raw bytes, in the old record's format, under ``"integer_hashes"``."""
    from envs.navigation import NavigationEnv

    env = NavigationEnv(n, sensors=sensors, task=task, seed=seed)
    gen = torch.Generator().manual_seed(seed + 1)
    td = env.reset()
    digests = {k: hashlib.sha256() for k in INTEGER_KEYS}
    for k in INTEGER_KEYS:
        if k in td.keys():
            digests[k].update(td.get(k).numpy().tobytes())
    episodes: list[list[int]] = []
    means: dict[str, list] = {"reward": [], "position": [], "observation": [], "time": []}
    for step in range(steps):
        td.set("action", (torch.rand(n, 1, generator=gen) - 0.5) * 2 * torch.pi)
        out, td = env.step_and_maybe_reset(td)
        nxt = out.get("next")
        for k in INTEGER_KEYS:
            digests[k].update(nxt.get(k).numpy().tobytes())
        done = nxt.get("done").reshape(-1)
        for i in done.nonzero().flatten().tolist():
            episodes.append([step, i, int(nxt.get("success").reshape(-1)[i]), int(nxt.get("failure").reshape(-1)[i]),
                             int(nxt.get("step_count").reshape(-1)[i])])
        for k in ("reward", "position", "observation", "time"):
            v = nxt.get(k).to(torch.float64)
            means[k].append(v.reshape(n, -1).mean(0).tolist())
    return {"episodes": episodes, "finished_episodes": len(episodes), "means": means,
            "integer_hashes": {k: d.hexdigest() for k, d in digests.items()}}


def all_rollouts() -> dict:
    return {f"{task}/{sensors}": rollout(task, sensors) for task, sensors in CASES}


def _rounded(x):
    return [_rounded(v) for v in x] if isinstance(x, list) else float(f"{x:.9g}")


if __name__ == "__main__":
    if "--write" in sys.argv or "--check-legacy" in sys.argv:
        cases = all_rollouts()
        old = json.loads(RECORD.read_text())
        legacy = {c: old[c].get("legacy_integer_hashes", {k: old[c].get(k) for k in INTEGER_KEYS}) for c in old}
        bad = [c for c in cases if cases[c]["integer_hashes"] != legacy[c]]
        if bad:
            sys.exit(f"the integers of {bad} differ from the legacy record: not writing")
        print("integers reproduce the legacy record's integer hashes")
        if "--write" in sys.argv:
            record = {c: {"episodes": r["episodes"], "finished_episodes": r["finished_episodes"],
                          "means": {k: _rounded(v) for k, v in r["means"].items()},
                          "legacy_integer_hashes": legacy[c]} for c, r in cases.items()}
            RECORD.write_text(json.dumps(record, separators=(",", ":")) + "\n")
            print(f"wrote {RECORD}")
    else:
        print(json.dumps(all_rollouts(), indent=1))
