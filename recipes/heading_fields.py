"""Draw the heading fields of saved policies side by side: each policy's mean heading over the domain for one
target at one instant, over the vorticity (the letter's Fig. 5 view), on the first policy's task.

    python recipes/heading_fields.py results/study_track/policies/track_seed0.pt \
        results/study_published/policies/velocity_seed0.pt --out runs/heading_fields.png
    python recipes/heading_fields.py POLICY... --t 2.5 --target 5 2.05 --out fields.png

A swimmer that remembers its track (``track``, ``track_vorticity``) is drawn after one step of its own from t − Δt
(`navrl.experiment.figures.heading_field`), so that its field is not its blind first guess; the others start at
the grid's points at t.  One policy per sensor set.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from navrl.experiment.export import load_policy, task_config
from navrl.experiment.provenance import provenance
from navrl.studies.figures import fig_heading_fields


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("policies", nargs="+", type=Path, help="exported policy files (one per sensor set)")
    p.add_argument("--out", type=Path, required=True, help="the PNG to write")
    p.add_argument("--t", type=float, default=0.0, help="flow time of the field (default 0)")
    p.add_argument("--target", type=float, nargs=2, default=None, help="target (default: the task's disk centre)")
    args = p.parse_args(argv)
    origin = provenance(argv, script=__file__)
    policies, task = {}, None
    for path in args.policies:
        try:
            module, payload = load_policy(path)
        except FileNotFoundError as e:
            p.error(str(e))
        sensors = payload["sensors"]
        if sensors in policies:
            p.error(f"two policies of the sensor set {sensors!r}: give one of each")
        task = task if task is not None else task_config(payload)
        policies[sensors] = (module, path.stem)
    fig = fig_heading_fields(policies, target=tuple(args.target) if args.target else None, t=args.t, task=task)
    fig.text(0.005, 0.005, " ".join(origin["argv"]), fontsize=6, color="0.4")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"figure: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
