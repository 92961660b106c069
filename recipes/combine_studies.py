"""One table and one success figure for several studies of the same task, e.g. the letter's three swimmers and
the track swimmers trained beside them.

    python recipes/combine_studies.py results/study_published results/study_track \
        --out results/study_track/with_published

Reads each study's `summary.json` (`recipes/reproduce.py` writes it), keeps each swimmer from the first study that
has it (the naive row from the first), and writes `<out>/swimmers.csv` (the study's own table, `swimmers.csv`, with
a last column saying which study each row comes from) and `<out>/success_rates.png` (the study's figure (b)
over all of them).  Studies of different tasks are refused: their numbers do not share a scale.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from navrl.experiment.provenance import provenance
from navrl.studies.figures import fig_success_rates
from navrl.studies.study import write_swimmers_table


def combined_table(studies: list[Path]) -> tuple[dict[str, dict], dict[str, str], str]:
    """(swimmer -> its row of `summary.json`'s table, swimmer -> the study it comes from, the task's name)."""
    table, source, task = {}, {}, None
    for study in studies:
        path = study / "summary.json"
        if not path.is_file():
            raise SystemExit(f"error: {path} not found: give study folders that recipes/reproduce.py wrote")
        summary = json.loads(path.read_text())
        name = summary["study"]["task"]["name"]
        if task is not None and name != task:
            raise SystemExit(f"error: {study} is a study of the {name} task, {studies[0]} of the {task} task")
        task = name
        for swimmer, row in summary["swimmers"].items():
            if swimmer not in table:
                table[swimmer], source[swimmer] = row, study.as_posix()
    return table, source, task


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("studies", nargs="+", type=Path, help="study folders (each with its summary.json)")
    p.add_argument("--out", type=Path, required=True, help="folder for swimmers.csv and success_rates.png")
    args = p.parse_args(argv)
    origin = provenance(argv, script=__file__)
    table, source, task = combined_table(args.studies)
    args.out.mkdir(parents=True, exist_ok=True)
    write_swimmers_table(args.out / "swimmers.csv", table, task, source)
    fig = fig_success_rates(table, task)
    fig.text(0.005, 0.005, " ".join(origin["argv"]) + f"  (commit {str(origin['git_commit'])[:7]})", fontsize=5,
             color="0.4")
    fig.savefig(args.out / "success_rates.png", dpi=110)
    (args.out / "provenance.json").write_text(json.dumps(origin, indent=2) + "\n")
    for name, row in table.items():
        std = "" if row["success_std"] is None else f" ± {100 * row['success_std']:.1f}"
        print(f"{name:16s} {100 * row['success_mean']:6.1f}{std} %  ({row['runs']} runs, {source[name]})")
    print(f"wrote {args.out}/swimmers.csv, success_rates.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
