"""Validate a flow dataset against 2-D reference values, and draw it.

    python -m envs.flow.cfd.validate                       # the packaged dataset
    python -m envs.flow.cfd.validate other.h5 --compare envs/flow/data/cylinder_re400.h5   # grid-convergence line

Prints St, mean C_d and C_l amplitude against the reference ranges, the steadiness of the lift, blockage, the
periodicity of the raw simulation, the divergence of the stored velocity, and writes a PNG with a vorticity snapshot
and the force history.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

from ..field import FlowField
from .solver import strouhal_reference

#: approximate 2-D mean drag and lift amplitude of a cylinder, Re -> (C_d, C_l amplitude) (docs/flow.md, "Validation");
#: between the listed Re the reference is interpolated linearly in log Re, outside them there is none
FORCE_REFERENCE = {100.0: (1.33, 0.33), 200.0: (1.33, 0.70), 400.0: (1.40, 1.10)}
#: accepted C_d and C_l as fractions of the reference: C_d may sit high (staircase walls bias it up 5–10 % at 16–32
#: cells per D), C_l ±18 % (blockage and Mach number move it); at Re = 400 these are [1.30, 1.69] and [0.90, 1.30]
CD_RANGE, CL_RANGE = (0.93, 1.21), (0.82, 1.18)


def force_reference(re: float) -> tuple[float, float] | None:
    """(C_d, C_l amplitude) 2-D reference at `re` (`FORCE_REFERENCE`, log-linear between its points), or None
    outside [100, 400], where this project has no reference to judge the forces by."""
    points = sorted(FORCE_REFERENCE)
    if not points[0] <= re <= points[-1]:
        return None
    for lo, hi in zip(points, points[1:], strict=False):
        if lo <= re <= hi:
            w = (math.log(re) - math.log(lo)) / (math.log(hi) - math.log(lo))
            return tuple((1 - w) * a + w * b for a, b in zip(FORCE_REFERENCE[lo], FORCE_REFERENCE[hi], strict=True))
    return FORCE_REFERENCE[points[-1]]


def _force_bound(index: int, fraction: float):
    def bound(attrs: dict) -> float | None:
        ref = force_reference(float(attrs["re"]))
        return None if ref is None else fraction * ref[index]

    return bound


# acceptance ranges (see docs/flow.md): St within 3 % of Henderson's 2-D fit, the forces around their Re's reference
CHECKS = {
    "strouhal": ("St", lambda a: 0.97 * strouhal_reference(a["re"]), lambda a: 1.03 * strouhal_reference(a["re"])),
    "cd_mean": ("mean C_d", _force_bound(0, CD_RANGE[0]), _force_bound(0, CD_RANGE[1])),
    "cl_amplitude": ("C_l amplitude", _force_bound(1, CL_RANGE[0]), _force_bound(1, CL_RANGE[1])),
    "lift_ptp_spread": ("lift peak-to-peak spread", lambda a: 0.0, lambda a: 0.01),
    "blockage": ("blockage", lambda a: 0.0, lambda a: 0.065),
    "periodicity_error": ("raw periodicity error", lambda a: 0.0, lambda a: 0.01),
}


def divergence_stats(flow: FlowField) -> dict[str, float]:
    """RMS of ∇·u over the stored cycle relative to the RMS vorticity, away from the cylinder wall."""
    u = flow.data[..., flow.channel_index("u")].double()
    v = flow.data[..., flow.channel_index("v")].double()
    w = flow.data[..., flow.channel_index("omega")].double()
    div = torch.gradient(u, spacing=flow.dx, dim=2)[0] + torch.gradient(v, spacing=flow.dy, dim=1)[0]
    x = flow.x_grid().view(1, -1)
    y = flow.y_grid().view(-1, 1)
    away = (x * x + y * y).sqrt() > 0.5 + 2 * flow.dx
    away = away.expand_as(div[0]).unsqueeze(0).expand_as(div)
    rms_div = div[away].pow(2).mean().sqrt().item()
    rms_w = w[away].pow(2).mean().sqrt().item()
    return {"divergence_rms": rms_div, "vorticity_rms": rms_w, "divergence_relative": rms_div / rms_w}


def check(attrs: dict) -> list[tuple[str, float, float | None, float | None, bool | None]]:
    """(label, value, low, high, passed) per check the dataset has a value for; low, high and passed are None where
    there is no reference at this Re (the value is reported, not judged)."""
    rows = []
    for key, (label, lo, hi) in CHECKS.items():
        if key in attrs:
            value, a, b = float(attrs[key]), lo(attrs), hi(attrs)
            rows.append((label, value, a, b, None if a is None else a <= value <= b))
    return rows


def plot(flow: FlowField, forces: np.ndarray | None, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(8, 8.2), gridspec_kw={"height_ratios": [3, 1.2]})
    w = flow.snapshot("omega", 0.0).cpu().numpy()
    x0, x1, y0, y1 = flow.bounds
    im = ax.imshow(w, origin="lower", extent=(x0, x1, y0, y1), cmap="RdBu_r", vmin=-3, vmax=3)
    ax.add_patch(Circle((0, 0), 0.5, color="0.3"))
    ax.add_patch(Rectangle((-2, -6), 16, 12, fill=False, ls="--", lw=0.8, color="k"))
    ax.add_patch(Circle((5, -2.05), 2.0, fill=False, color="tab:red", lw=1.2))
    ax.add_patch(Circle((5, 2.05), 2.0, fill=False, color="tab:green", lw=1.2))
    a = flow.attrs
    ax.set_title(
        f"vorticity ω D/U∞ at t = 0, Re = {a.get('re', 0):g}, St = {a.get('strouhal', float('nan')):.4f}, "
        f"{a.get('diameter_cells', '?')} cells/D"
    )
    ax.set_xlabel("x / D")
    ax.set_ylabel("y / D")
    fig.colorbar(im, ax=ax, shrink=0.8)
    if forces is not None and len(forces):
        ax2.plot(forces[:, 0], forces[:, 2], lw=1, label="C_l")
        ax2.plot(forces[:, 0], forces[:, 1], lw=1, label="C_d")
        ax2.set_xlabel("t U∞ / D")
        ax2.legend(loc="upper right", ncol=2)
        ax2.set_title("forces over the cycles used for the statistics")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report(path: str | Path | None) -> tuple[FlowField, dict, np.ndarray | None]:
    import h5py

    flow = FlowField.load(path, channels=("u", "v", "omega"))
    with h5py.File(flow.attrs["path"], "r") as h5:
        forces = np.asarray(h5["forces"]) if "forces" in h5 else None
    out = {k: flow.attrs[k] for k in flow.attrs if isinstance(flow.attrs[k], int | float | str)}
    out.update(divergence_stats(flow))
    return flow, out, forces


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m envs.flow.cfd.validate", description=__doc__.split("\n\n")[0])
    p.add_argument("path", nargs="?", default=None, help="dataset (default: the packaged Re = 400 wake)")
    p.add_argument("--compare", default=None, help="a second dataset (e.g. another resolution) to compare with")
    p.add_argument("--figure", type=Path, default=None,
                   help="PNG to write (default: docs/figures/flow_validation.png for the packaged wake, "
                        "<dataset>_validation.png beside any other dataset; with --json, none unless given)")
    p.add_argument("--json", action="store_true", help="print machine-readable results instead of a table")
    args = p.parse_args(argv)

    if args.figure is None and not args.json:  # another dataset's figure never replaces the shipped wake's in the docs
        args.figure = (Path("docs/figures/flow_validation.png") if args.path is None
                       else Path(args.path).with_name(Path(args.path).stem + "_validation.png"))
    flow, res, forces = report(args.path)
    rows = check(res)
    comparison = None
    if args.compare:
        _, other, _ = report(args.compare)
        comparison = {
            "other": args.compare,
            "other_diameter_cells": other.get("diameter_cells"),
            **{f"{k}_change": res[k] / other[k] - 1 for k in ("strouhal", "cd_mean", "cl_amplitude") if k in other},
        }
    if args.figure is not None:
        plot(flow, forces, args.figure)
    if args.json:  # machine-readable output writes no file of its own accord
        figure = None if args.figure is None else str(args.figure)
        print(json.dumps({"results": res, "checks": [r[0:1] + r[1:] for r in rows], "comparison": comparison,
                          "figure": figure}, indent=2))
    else:
        print(f"dataset: {res['path']}")
        print(
            f"grid {flow.shape[1]} x {flow.shape[0]} at {flow.dx:g} D, {flow.n_t} snapshots over {flow.period:.4f} D/U∞"
        )
        print(f"solver: {res.get('solver')}, {res.get('diameter_cells')} cells/D, u_lattice {res.get('u_lattice')}")
        print(f"{'quantity':28s} {'value':>10s}   accepted range")
        for label, value, lo, hi, ok in rows:
            if ok is None:
                print(f"{label:28s} {value:10.4f}   (no 2-D reference at Re = {res['re']:g}: not judged)")
            else:
                print(f"{label:28s} {value:10.4f}   [{lo:.4f}, {hi:.4f}]  {'ok' if ok else 'FAIL'}")
        print(f"{'St reference (Henderson)':28s} {strouhal_reference(res['re']):10.4f}")
        print(f"{'periodicity vs fluctuation':28s} {res.get('periodicity_error_fluctuation', float('nan')):10.4f}")
        print(f"{'divergence rms / ω rms':28s} {res['divergence_relative']:10.4f}")
        if comparison:
            print(f"against {args.compare} ({comparison['other_diameter_cells']} cells/D):")
            for k in ("strouhal", "cd_mean", "cl_amplitude"):
                if f"{k}_change" in comparison:
                    print(f"  {k:12s} change {comparison[f'{k}_change']:+.2%}")
        print(f"figure: {args.figure}")
    return 0 if all(r[-1] is not False for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
