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
import sys
from pathlib import Path

import numpy as np
import torch

from ..field import FlowField
from .solver import strouhal_reference

# acceptance ranges at Re = 400 (see docs/flow.md)
CHECKS = {
    "strouhal": ("St", lambda a: 0.97 * strouhal_reference(a["re"]), lambda a: 1.03 * strouhal_reference(a["re"])),
    "cd_mean": ("mean C_d", lambda a: 1.3, lambda a: 1.7),
    "cl_amplitude": ("C_l amplitude", lambda a: 0.9, lambda a: 1.3),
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


def check(attrs: dict) -> list[tuple[str, float, float, float, bool]]:
    rows = []
    for key, (label, lo, hi) in CHECKS.items():
        if key in attrs:
            value, a, b = float(attrs[key]), lo(attrs), hi(attrs)
            rows.append((label, value, a, b, a <= value <= b))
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
    p.add_argument("--figure", type=Path, default=Path("docs/figures/flow_validation.png"), help="PNG to write")
    p.add_argument("--json", action="store_true", help="print machine-readable results instead of a table")
    args = p.parse_args(argv)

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
    plot(flow, forces, args.figure)
    if args.json:
        print(
            json.dumps({"results": res, "checks": [r[0:1] + r[1:] for r in rows], "comparison": comparison}, indent=2)
        )
    else:
        print(f"dataset: {res['path']}")
        print(
            f"grid {flow.shape[1]} x {flow.shape[0]} at {flow.dx:g} D, {flow.n_t} snapshots over {flow.period:.4f} D/U∞"
        )
        print(f"solver: {res.get('solver')}, {res.get('diameter_cells')} cells/D, u_lattice {res.get('u_lattice')}")
        print(f"{'quantity':28s} {'value':>10s}   accepted range")
        for label, value, lo, hi, ok in rows:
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
    return 0 if all(r[-1] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
