"""Fixed cylinder episodes, hashed: the record `test_flow_presets.py` compares today's env against.

`python tests/cylinder_episodes.py --write` regenerated `tests/data/cylinder_episodes.json` once, from the env as it
was before the task was made independent of the cylinder (commit 63390f3); the test recomputes the same rollouts
and requires every hash to match, so the cylinder presets keep producing bit-identical episodes.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import torch

RECORD = Path(__file__).parent / "data" / "cylinder_episodes.json"
CASES = [("letter", "velocity"), ("letter", "vorticity"), ("published", "velocity"), ("published", "flow_blind")]
KEYS = ("observation", "reward", "position", "time", "done", "success", "failure", "step_count")


def rollout_hashes(task: str, sensors: str, n: int = 32, steps: int = 120, seed: int = 7) -> dict[str, str]:
    """sha256 of each key's values over `steps` steps of `n` swimmers steered by seeded random headings, resets
    included (`step_and_maybe_reset`), plus the number of finished episodes."""
    from envs.navigation import CylinderNavigationEnv

    env = CylinderNavigationEnv(n, sensors=sensors, task=task, seed=seed)
    gen = torch.Generator().manual_seed(seed + 1)
    td = env.reset()
    digests = {k: hashlib.sha256() for k in KEYS}
    for k in KEYS:
        if k in td.keys():
            digests[k].update(td.get(k).numpy().tobytes())
    finished = 0
    for _ in range(steps):
        td.set("action", (torch.rand(n, 1, generator=gen) - 0.5) * 2 * torch.pi)
        out, td = env.step_and_maybe_reset(td)
        nxt = out.get("next")
        finished += int(nxt.get("done").sum())
        for k in KEYS:
            digests[k].update(nxt.get(k).numpy().tobytes())
    return {**{k: d.hexdigest() for k, d in digests.items()}, "finished_episodes": finished}


def all_hashes() -> dict:
    return {f"{task}/{sensors}": rollout_hashes(task, sensors) for task, sensors in CASES}


if __name__ == "__main__":
    if "--write" in sys.argv:
        RECORD.parent.mkdir(exist_ok=True)
        RECORD.write_text(json.dumps(all_hashes(), indent=1) + "\n")
        print(f"wrote {RECORD}")
    else:
        print(json.dumps(all_hashes(), indent=1))
