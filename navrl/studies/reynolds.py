"""A family of cylinder wakes at several Reynolds numbers: generated on demand, validated, and swum through.

Only the Re = 400 wake ships with the package (12 MB; the others would add 12 MB each). Any other Re is generated
by our own solver the first time it is asked for (`python -m envs.flow.cfd`, with its progress bar and its resumable
checkpoint, so an interrupted generation continues), into a data folder (default ``runs/wakes/``, git-ignored),
then checked by `envs.flow.cfd.validate` exactly as the shipped one is: St against Henderson's 2-D fit, the forces
against their Re's 2-D reference, the lift's steadiness, blockage, periodicity and divergence.
"""

from __future__ import annotations

import re as re_module
import subprocess
import sys
from collections.abc import Sequence
from functools import cache
from pathlib import Path

from envs.flow.cfd.solver import CylinderConfig
from envs.flow.field import default_dataset_path
from envs.navigation import NavigationConfig
from navrl.experiment.config import EVAL_SEED
from navrl.experiment.evaluation import evaluate, evaluation_swimmers
from navrl.experiment.export import env_for, load_policy, task_config

__all__ = [
    "DEFAULT_DOMAIN", "FAMILY_DOMAIN", "WAKE_FAMILY", "ensure_wake", "family_domain", "generate_command",
    "success_by_wake", "trained_reynolds", "validate_wake", "wake_path", "wakes_from_files",
]

#: the Reynolds numbers of the family (the issue "Beyond one wake"); Re = 400 is the shipped wake
WAKE_FAMILY = (100.0, 200.0, 400.0, 1000.0)
#: the shipped wake's Re, and its name among the task's flows (`envs.navigation.flows.FLOWS`)
SHIPPED_RE = 400.0
SHIPPED_FLOW = "cylinder_re400"


#: the solver's default domain (x_min, x_max, half_height) in D: the shipped wake's
DEFAULT_DOMAIN = (CylinderConfig.x_min, CylinderConfig.x_max, CylinderConfig.half_height)
#: the domain the family's generated wakes come from: the inlet 16 D upstream and the walls at ±16 D. In the
#: solver's default domain Re = 100 and 200 shed 5.5 % and 3.4 % faster than the 2-D reference (outside the 3 %
#: band); here 2.2 % and 1.0 % (docs/study.md, "A family of wakes": the inlet and the walls act together).
#: Re = 1000 sheds 3.1 % slow here (0.1 % outside the band; −2.0 % in the solver's domain), probably resolution
FAMILY_DOMAIN = (-16.0, 22.0, 16.0)


def family_domain(re: float, domain: Sequence[float] | None = None) -> tuple[float, float, float] | None:
    """The domain of the family's wake at `re`: `domain` when one is given; else the shipped wake's (None) at
    Re = 400, which passes its validation there and on which every other result was measured; else
    `FAMILY_DOMAIN`."""
    if domain is not None:
        return _domain(domain)
    return None if re == SHIPPED_RE else FAMILY_DOMAIN


def _domain(domain: Sequence[float] | None) -> tuple[float, float, float] | None:
    """None for the solver's default domain, else the (x_min, x_max, half_height) triple, checked."""
    if domain is None:
        return None
    domain = tuple(float(d) for d in domain)
    if len(domain) != 3:
        raise ValueError(f"a domain is (x_min, x_max, half_height) in D, got {domain}")
    return None if domain == DEFAULT_DOMAIN else domain


def wake_path(re: float, data_dir: Path, diameter_cells: int = 32, domain: Sequence[float] | None = None) -> Path:
    """Where the wake at `re` lives: the packaged file for Re = 400 at 32 cells per D in the default domain, else
    ``<data_dir>/re<Re>_d<cells>.h5``, or ``<data_dir>/domain<x_min>_<x_max>_<half_height>/re<Re>_d<cells>.h5``
    for another domain (so a taller domain at Re = 400 is generated, not mistaken for the shipped wake)."""
    domain = _domain(domain)
    if re == SHIPPED_RE and diameter_cells == 32 and domain is None:
        return default_dataset_path()
    if domain is not None:
        data_dir = Path(data_dir) / ("domain" + "_".join(f"{d:g}" for d in domain))
    return Path(data_dir) / f"re{re:g}_d{diameter_cells}.h5"


def generate_command(re: float, out: Path, diameter_cells: int = 32, threads: int | None = None,
                     domain: Sequence[float] | None = None, extra: Sequence[str] = ()) -> list[str]:
    """The solver command that writes the wake at `re` to `out` (resumes from ``<out>.ckpt`` if interrupted)."""
    cmd = [sys.executable, "-m", "envs.flow.cfd", "--re", f"{re:g}", "--diameter-cells", str(diameter_cells),
           "--out", str(out)]
    if threads:
        cmd += ["--threads", str(threads)]
    if (domain := _domain(domain)) is not None:
        cmd += ["--domain", *(f"{d:g}" for d in domain)]
    return cmd + list(extra)


def ensure_wake(re: float, data_dir: Path, diameter_cells: int = 32, threads: int | None = None,
                domain: Sequence[float] | None = None, extra: Sequence[str] = ()) -> Path:
    """The wake at `re` (in `domain`, default the solver's), generated first if it is not there yet. Raises
    `RuntimeError` naming the command if the solver fails (e.g. a wake that does not become periodic within its
    time limit)."""
    path = wake_path(re, data_dir, diameter_cells, domain)
    if path.exists():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    cmd = generate_command(re, path, diameter_cells, threads, domain, extra)
    print(" ".join(cmd[1:]), flush=True)
    rc = subprocess.run(cmd).returncode
    if rc != 0 or not path.exists():
        raise RuntimeError(f"the solver stopped with exit code {rc} for Re = {re:g}: {' '.join(cmd[1:])} "
                           "(rerun it to resume from its checkpoint)")
    return path


def validate_wake(path: Path) -> dict:
    """`envs.flow.cfd.validate`'s numbers and checks for one dataset: {"results": {...}, "checks": [...], "ok"}."""
    from envs.flow.cfd.validate import check, report

    _, res, _ = report(path)
    checks = [{"quantity": label, "value": value, "low": lo, "high": hi, "passed": ok}
              for label, value, lo, hi, ok in check(res)]
    keep = ("re", "strouhal", "strouhal_reference", "cd_mean", "cl_amplitude", "lift_ptp_spread", "blockage",
            "periodicity_error", "divergence_relative", "diameter_cells", "shedding_period")
    return {"path": str(path), "results": {k: res[k] for k in keep if k in res}, "checks": checks,
            "ok": all(c["passed"] is not False for c in checks)}


#: the file name `wake_path` gives a generated wake
_WAKE_NAME = re_module.compile(r"re(?P<re>\d+(?:\.\d+)?)_d\d+\.h5")


@cache
def _dataset_re(path: str) -> float | None:
    import h5py

    with h5py.File(path, "r") as f:
        re = f.attrs.get("re")
    return None if re is None else float(re)


def wakes_from_files(files: Sequence[str | Path]) -> dict[float, Path]:
    """{Re: path} for the given wake files, each one's Re read from its own attributes; ``cylinder_re400`` is the
    shipped wake. Raises ValueError for a missing file, a file that records no Re, or two wakes at one Re."""
    out: dict[float, Path] = {}
    for f in files:
        path = default_dataset_path() if str(f) == SHIPPED_FLOW else Path(f)
        if not path.is_file():
            raise ValueError(f"no wake file {path} (generate one with `python -m envs.flow.cfd --re RE --out {path}`)")
        re = _dataset_re(str(path))
        if re is None:
            raise ValueError(f"{path} records no Reynolds number: not a wake from our solver")
        if re in out:
            raise ValueError(f"two wakes at Re = {re:g}: {out[re]} and {path}; give one per Re")
        out[re] = path
    return out


def trained_reynolds(payload: dict) -> tuple[float, ...] | None:
    """The Reynolds numbers of the wakes a policy was trained on, from its file's task record: ``(400.0,)`` for the
    shipped wake (and for policy files from before flows were recorded), several for a mixture
    (``--flow a.h5,b.h5,cylinder_re400``); None if a member is not a cylinder wake (the double gyre). A member
    file that is no longer there (a policy trained on another machine) is read from its name if `wake_path` gave
    it (``re200_d32.h5``), else the policy counts as trained on another flow."""
    flow = payload.get("task", {}).get("flow") or SHIPPED_FLOW
    res = []
    for member in (m.strip() for m in str(flow).split(",") if m.strip()):
        if member == SHIPPED_FLOW:
            res.append(SHIPPED_RE)
        elif Path(member).suffix in (".h5", ".hdf5") and Path(member).exists():
            re = _dataset_re(str(member))
            if re is None:
                return None
            res.append(re)
        elif match := _WAKE_NAME.fullmatch(Path(member).name):  # moved or on another machine: `wake_path`'s name
            res.append(float(match["re"]))
        else:
            return None
    return tuple(sorted(set(res)))


def success_by_wake(policies: Sequence[Path], wakes: dict[float, Path], episodes: int = 2500,
                    task: NavigationConfig | None = None, seed: int = EVAL_SEED) -> list[dict]:
    """Each policy, unchanged, on each wake (its own task otherwise): one row per (policy, Re), with the Re it was
    trained on (`trained_reynolds`)."""
    rows = []
    for path in map(Path, policies):
        module, payload = load_policy(path)
        config = task if task is not None else task_config(payload)
        for re, wake in sorted(wakes.items()):
            env = env_for(payload, evaluation_swimmers(episodes), config=config, flow=str(wake))
            res = evaluate(env, module, episodes, seed=seed, keep_trajectories=0)
            seed_of = path.stem.rsplit("_seed", 1)[1] if "_seed" in path.stem else ""
            rows.append({"policy": str(path), "swimmer": payload["sensors"], "seed": seed_of, "re": re,
                         "trained_on": trained_reynolds(payload),
                         "flow": str(wake), "episodes": res.episodes, "success_rate": res.success_rate,
                         "outcomes": res.failure_breakdown()})
            print(f"{path.name:24s} Re {re:6g}: {100 * res.success_rate:6.2f} %", flush=True)
    return rows
