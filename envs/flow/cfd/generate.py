"""Run the cylinder simulation to a periodic state, measure the shedding period, record whole periods to HDF5.

Phases, each resumable from a checkpoint:
1. spin-up: advance until the last `check_cycles` lift cycles agree in period and peak-to-peak within tolerance;
2. record: snapshots at `snapshots_per_period` equally spaced phases over `periods` whole periods, plus one extra
   snapshot one period after the first, to measure how periodic the raw simulation is;
3. write: the stored window at the storage spacing, float16 with gzip, and every attribute a user needs.
"""

from __future__ import annotations

import os
import shlex
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..field import write_dataset
from .shedding import shedding_stats
from .solver import CylinderConfig, CylinderFlowSolver, strouhal_reference

FIELDS = ("u", "v", "omega", "p")


@dataclass
class RecordingPlan:
    """What to record and how the run decides that the wake is periodic."""

    snapshots_per_period: int = 48
    periods: int = 1
    store_spacing: float = 1.0 / 16.0
    window: tuple[float, float, float, float] = (-2.5, 14.5, -6.5, 6.5)  # x_min, x_max, y_min, y_max in D
    min_time: float = 30.0
    max_time: float = 400.0
    check_cycles: int = 8
    period_tolerance: float = 0.005
    ptp_tolerance: float = 0.005

    def __post_init__(self) -> None:
        if self.snapshots_per_period < 4:
            raise ValueError("snapshots_per_period must be at least 4")
        if self.periods < 1:
            raise ValueError("periods must be at least 1")
        x0, x1, y0, y1 = self.window
        if not (x1 > x0 and y1 > y0):
            raise ValueError(f"empty window {self.window}")


@dataclass
class _Progress:
    phase: str = "spinup"
    forces: list = field(default_factory=list)  # chunks of (n, 3) arrays: t, C_d, C_l
    period: float | None = None
    stats_start: float | None = None
    record_start_step: int | None = None
    frames: list = field(default_factory=list)  # stored-window frames, (4, ny, nx) float32 each
    next_frame: int = 0
    raw_first: np.ndarray | None = None
    raw_last: np.ndarray | None = None


def _window_slices(cfg: CylinderConfig, plan: RecordingPlan) -> tuple[slice, slice, int]:
    stride_f = plan.store_spacing * cfg.diameter_cells
    stride = round(stride_f)
    if abs(stride_f - stride) > 1e-9 or stride < 1:
        raise ValueError(
            f"store spacing {plan.store_spacing} D must be a whole number of lattice cells "
            f"(1/{cfg.diameter_cells} D); pick diameter_cells as a multiple of {round(1 / plan.store_spacing)}"
        )
    x0, x1, y0, y1 = plan.window
    if x0 < cfg.x_min + cfg.inlet_sponge_length or x1 > cfg.x_max - cfg.sponge_length:
        raise ValueError(f"window x-range {x0, x1} reaches into a sponge layer of the simulation domain")
    if y0 < -cfg.half_height or y1 > cfg.half_height:
        raise ValueError(f"window y-range {y0, y1} lies outside the simulation domain")

    def index(v: float, origin: float) -> int:
        k = (v - origin) * cfg.diameter_cells
        if abs(k - round(k)) > 1e-6 or round(k) % stride:
            raise ValueError(f"window edge {v} is not on the storage grid of spacing {plan.store_spacing}")
        return round(k)

    ix0, ix1 = index(x0, cfg.x_min), index(x1, cfg.x_min)
    iy0, iy1 = index(y0, -cfg.half_height), index(y1, -cfg.half_height)
    return slice(iy0, iy1 + 1, stride), slice(ix0, ix1 + 1, stride), stride


def _atomic_save(obj: dict, path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


class CylinderWakeRun:
    """One dataset-generation run: a solver, a recording plan, and the progress so far (checkpointable)."""

    def __init__(
        self,
        config: CylinderConfig,
        plan: RecordingPlan,
        out: str | Path,
        checkpoint: str | Path | None = None,
        device: str = "cpu",
        compile: bool = True,
        checkpoint_every: float = 120.0,
        command: str | None = None,
        progress: bool = True,
    ) -> None:
        self.config, self.plan = config, plan
        self.out = Path(out)
        self.checkpoint = Path(checkpoint) if checkpoint else self.out.with_suffix(".ckpt")
        self.checkpoint_every = checkpoint_every
        self.command = command or " ".join(
            shlex.quote(a) for a in [Path(sys.executable).name, "-m", "envs.flow.cfd", *sys.argv[1:]]
        )
        self.show_progress = progress
        self.rows, self.cols, self.stride = _window_slices(config, plan)
        self.solver = CylinderFlowSolver(config, device=device, compile=compile)
        self.progress = _Progress()
        self.wall_steps = 0
        self.wall_seconds = 0.0
        self._last_save = time.monotonic()

    # --------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        p = self.progress
        return {
            "format": "navrl-cfd-checkpoint",
            "solver": self.solver.state_dict(),
            "plan": asdict(self.plan),
            "phase": p.phase,
            "forces": torch.from_numpy(np.concatenate(p.forces))
            if p.forces
            else torch.zeros(0, 3, dtype=torch.float64),
            "period": p.period,
            "stats_start": p.stats_start,
            "record_start_step": p.record_start_step,
            "frames": torch.from_numpy(np.stack(p.frames)) if p.frames else None,
            "next_frame": p.next_frame,
            "raw_first": None if p.raw_first is None else torch.from_numpy(p.raw_first),
            "raw_last": None if p.raw_last is None else torch.from_numpy(p.raw_last),
            "wall_steps": self.wall_steps,
            "wall_seconds": self.wall_seconds,
        }

    def load_state_dict(self, state: dict) -> None:
        if state.get("format") != "navrl-cfd-checkpoint":
            raise ValueError("not a navrl CFD checkpoint")
        # the stopping rules (times, tolerances) may change between sessions; what is recorded may not
        fixed = ("snapshots_per_period", "periods", "store_spacing", "window")
        now = asdict(self.plan)
        changed = [k for k in fixed if tuple(np.atleast_1d(state["plan"][k])) != tuple(np.atleast_1d(now[k]))]
        if changed:
            raise ValueError(f"the checkpoint was written with different {changed}; use --restart to start afresh")
        self.solver.load_state_dict(state["solver"])
        p = self.progress
        p.phase = state["phase"]
        p.forces = [state["forces"].numpy()] if len(state["forces"]) else []
        p.period = state["period"]
        p.stats_start = state["stats_start"]
        p.record_start_step = state["record_start_step"]
        p.frames = list(state["frames"].numpy()) if state["frames"] is not None else []
        p.next_frame = int(state["next_frame"])
        p.raw_first = None if state["raw_first"] is None else state["raw_first"].numpy()
        p.raw_last = None if state["raw_last"] is None else state["raw_last"].numpy()
        self.wall_steps = state["wall_steps"]
        self.wall_seconds = state["wall_seconds"]

    def save_checkpoint(self) -> None:
        self.checkpoint.parent.mkdir(parents=True, exist_ok=True)
        _atomic_save(self.state_dict(), self.checkpoint)
        self._last_save = time.monotonic()

    def try_resume(self) -> bool:
        if not self.checkpoint.exists():
            return False
        state = torch.load(self.checkpoint, weights_only=True)
        self.load_state_dict(state)
        return True

    # --------------------------------------------------------------- stepping
    def _advance(self, n_steps: int) -> None:
        start = time.perf_counter()
        step0 = self.solver.steps
        coeffs = self.solver.run(n_steps).numpy()
        if not np.isfinite(coeffs).all():
            raise FloatingPointError(
                f"the simulation diverged before t = {self.solver.time:.2f} D/U∞ (non-finite forces); "
                "lower --u-lattice or raise --diameter-cells"
            )
        t = (step0 + 1 + np.arange(n_steps)) * self.config.dt
        self.progress.forces.append(np.column_stack([t, coeffs]))
        self.wall_seconds += time.perf_counter() - start
        self.wall_steps += n_steps
        if time.monotonic() - self._last_save > self.checkpoint_every:
            self.save_checkpoint()

    def forces(self) -> np.ndarray:
        p = self.progress
        if len(p.forces) > 1:
            p.forces = [np.concatenate(p.forces)]
        return p.forces[0] if p.forces else np.zeros((0, 3))

    def _window_fields(self) -> tuple[np.ndarray, np.ndarray]:
        """(stored-window frame (4, ny, nx), raw-resolution (u, v) over the window)."""
        fields = self.solver.fields()
        rows_raw = slice(self.rows.start, self.rows.stop)
        cols_raw = slice(self.cols.start, self.cols.stop)
        stored = np.stack([fields[k][self.rows, self.cols].cpu().numpy() for k in FIELDS]).astype(np.float32)
        raw = np.stack([fields[k][rows_raw, cols_raw].cpu().numpy() for k in ("u", "v")]).astype(np.float32)
        return stored, raw

    def mlups(self) -> float:
        return self.config.nx * self.config.ny * self.wall_steps / max(self.wall_seconds, 1e-9) / 1e6

    # --------------------------------------------------------------- phases
    def run(self) -> Path:
        cfg, plan, p = self.config, self.plan, self.progress
        chunk = max(1, round(1.0 / cfg.dt))  # one D/U∞ per chunk
        bar = tqdm(
            total=round(plan.max_time, 1),
            unit="D/U",
            desc="spin-up",
            disable=not self.show_progress,
            mininterval=1.0,
            bar_format="{l_bar}{bar}| {n:.1f}/{total:.0f} D/U∞ [{elapsed}<{remaining}{postfix}]",
        )
        bar.update(round(self.solver.time, 1))
        try:
            while p.phase == "spinup":
                if self.solver.time >= plan.max_time:
                    raise RuntimeError(
                        f"shedding did not become periodic within {plan.max_time} D/U∞; "
                        "raise --max-time or loosen the tolerances"
                    )
                t_before = self.solver.time
                self._advance(chunk)
                bar.update(self.solver.time - t_before)
                if self.solver.time < plan.min_time:
                    continue
                f = self.forces()
                stats = shedding_stats(f[:, 0], f[:, 1], f[:, 2], last_cycles=plan.check_cycles)
                if stats is None:
                    continue
                bar.set_postfix_str(
                    f"St={stats.strouhal:.4f} period spread={stats.period_spread:.2%} "
                    f"lift ptp spread={stats.ptp_spread:.2%} {self.mlups():.0f} MLUPS"
                )
                if stats.period_spread < plan.period_tolerance and stats.ptp_spread < plan.ptp_tolerance:
                    p.period = stats.period
                    p.stats_start = stats.start
                    p.record_start_step = self.solver.steps
                    p.phase = "record"
                    self.save_checkpoint()

            if p.phase == "record":
                bar.set_description("recording")
                n_frames = plan.snapshots_per_period * plan.periods
                steps_per_period = p.period / cfg.dt
                for k in range(p.next_frame, n_frames + 1):
                    target = p.record_start_step + round(k * steps_per_period / plan.snapshots_per_period)
                    t_before = self.solver.time
                    if target > self.solver.steps:
                        self._advance(target - self.solver.steps)
                    bar.update(self.solver.time - t_before)
                    stored, raw = self._window_fields()
                    if k < n_frames:
                        p.frames.append(stored)
                    if k == 0:
                        p.raw_first = raw
                    if k == plan.snapshots_per_period:
                        p.raw_last = raw
                    p.next_frame = k + 1
                p.phase = "write"
                self.save_checkpoint()
            bar.set_description("writing")
            path = self.write()
            bar.close()
        except FloatingPointError:
            bar.close()  # a diverged state is not worth resuming from
            raise
        except BaseException:
            bar.close()
            self.save_checkpoint()
            raise
        self.checkpoint.unlink(missing_ok=True)
        return path

    # --------------------------------------------------------------- output
    def summary(self) -> dict:
        """Shedding statistics over every whole cycle from the periodicity check to the end of the recording, and
        the periodicity of the raw simulation (a frame against the same phase one period later)."""
        cfg, p = self.config, self.progress
        f = self.forces()
        stats = shedding_stats(f[:, 0], f[:, 1], f[:, 2], since=p.stats_start)
        a, b = p.raw_first, p.raw_last
        mean = np.mean(np.stack(p.frames)[:, :2], axis=0)
        periodic_rel = float(np.linalg.norm(b - a) / np.linalg.norm(a))
        # the same difference relative to the fluctuation about the time-mean (a stricter measure)
        fluct = a - np.stack([_upsample(mean[c], a.shape[1:], self.stride) for c in range(2)])
        periodic_fluct = float(np.linalg.norm(b - a) / np.linalg.norm(fluct))
        st_ref = strouhal_reference(cfg.re)
        return {
            "shedding_period": stats.period,
            "strouhal": stats.strouhal,
            "strouhal_reference": st_ref,
            "strouhal_error": stats.strouhal / st_ref - 1,
            "cd_mean": stats.cd_mean,
            "cl_amplitude": stats.cl_amplitude,
            "period_spread": stats.period_spread,
            "lift_ptp_spread": stats.ptp_spread,
            "stats_cycles": len(stats.periods),
            "periodicity_error": periodic_rel,
            "periodicity_error_fluctuation": periodic_fluct,
            "blockage": cfg.blockage,
            "mlups": self.mlups(),
            "wall_seconds": self.wall_seconds,
            "simulated_time": self.solver.time,
        }

    def write(self) -> Path:
        cfg, plan, p = self.config, self.plan, self.progress
        summary = self.summary()
        frames = np.stack(p.frames)  # (n_t, 4, ny, nx)
        x0, _, y0, _ = plan.window
        f = self.forces()
        keep = f[:, 0] >= p.stats_start - p.period
        forces = f[keep][:: max(1, round(0.01 / cfg.dt))].astype(np.float32)
        attrs = {
            "re": cfg.re,
            "diameter": 1.0,
            "u_inf": 1.0,
            "units": "lengths in D, velocities in U_inf, time in D/U_inf, vorticity in U_inf/D, "
            "pressure in rho U_inf^2 relative to the free stream",
            "n_periods": plan.periods,
            "cylinder_center": (0.0, 0.0),
            "cylinder_radius": 0.5,
            "solver": "D2Q9 lattice Boltzmann, regularised BGK, Bouzidi bounce-back, free-slip walls, "
            "equilibrium inlet, inlet and outlet sponges (navrl envs.flow.cfd)",
            "diameter_cells": cfg.diameter_cells,
            "u_lattice": cfg.u_lattice,
            "tau": cfg.tau,
            "domain": (cfg.x_min, cfg.x_max, -cfg.half_height, cfg.half_height),
            "sponge_length": cfg.sponge_length,
            "forces_columns": "t, C_d, C_l",
            "creation_command": self.command,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            **summary,
            # the period the snapshots were recorded with (from the cycles that passed the periodicity check);
            # the summary's St comes from every cycle up to the end of the recording and agrees to ~1e-5
            "shedding_period": p.period,
            "shedding_period_all_cycles": summary["shedding_period"],
        }
        return write_dataset(
            self.out,
            {name: frames[:, c] for c, name in enumerate(FIELDS)},
            x0,
            y0,
            plan.store_spacing,
            plan.store_spacing,
            p.period / plan.snapshots_per_period,
            attrs,
            extra={"forces": forces},
        )


def _upsample(field: np.ndarray, shape: tuple[int, int], stride: int) -> np.ndarray:
    """Nearest-neighbour upsampling of a stored-grid field onto the raw grid, for the fluctuation norm only."""
    up = np.repeat(np.repeat(field, stride, axis=0), stride, axis=1)
    return up[: shape[0], : shape[1]]


def expected_seconds(config: CylinderConfig, simulated_time: float, mlups: float = 100.0) -> float:
    """Rough wall time of a run at a given throughput, for progress messages."""
    return config.nx * config.ny * simulated_time / config.dt / (mlups * 1e6)
