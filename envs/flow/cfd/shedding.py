"""Shedding statistics from a lift signal: cycles, period, amplitude, and when the wake counts as periodic."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SheddingStats:
    """Statistics over whole lift cycles (upward zero crossing to upward zero crossing)."""

    periods: np.ndarray  # (n_cycles,) in D/U∞
    peak_to_peak: np.ndarray  # (n_cycles,) lift peak-to-peak per cycle
    cd_mean: float  # mean drag over the cycles
    start: float  # time of the first crossing used
    end: float  # time of the last crossing used

    @property
    def period(self) -> float:
        return float(self.periods.mean())

    @property
    def strouhal(self) -> float:
        return 1.0 / self.period

    @property
    def cl_amplitude(self) -> float:
        return float(self.peak_to_peak.mean() / 2)

    @property
    def period_spread(self) -> float:
        """(max − min) / mean of the cycle periods."""
        return float(np.ptp(self.periods) / self.periods.mean())

    @property
    def ptp_spread(self) -> float:
        """(max − min) / mean of the per-cycle lift peak-to-peak: the 'steady amplitude' measure."""
        return float(np.ptp(self.peak_to_peak) / self.peak_to_peak.mean())


def upward_crossings(t: np.ndarray, signal: np.ndarray) -> np.ndarray:
    """Times where the signal crosses zero upwards, linearly interpolated between samples."""
    k = np.nonzero((signal[:-1] < 0) & (signal[1:] >= 0))[0]
    frac = -signal[k] / (signal[k + 1] - signal[k])
    return t[k] + frac * (t[k + 1] - t[k])


def shedding_stats(
    t: np.ndarray, cd: np.ndarray, cl: np.ndarray, last_cycles: int | None = None, since: float | None = None
) -> SheddingStats | None:
    """Stats over the last `last_cycles` whole lift cycles, or those starting at or after `since` (all if neither).

    Returns None when there are too few cycles.
    """
    # remove the mean lift so crossings mark the cycle even if the lift is slightly biased
    crossings = upward_crossings(t, cl - cl[len(cl) // 2 :].mean())
    if since is not None:
        crossings = crossings[crossings >= since - 1e-9]
    if len(crossings) < 3:
        return None
    if last_cycles is not None:
        if len(crossings) < last_cycles + 1:
            return None
        crossings = crossings[-(last_cycles + 1) :]
    periods = np.diff(crossings)
    ptp = np.empty(len(periods))
    for j in range(len(periods)):
        m = (t >= crossings[j]) & (t < crossings[j + 1])
        ptp[j] = np.ptp(cl[m])
    m = (t >= crossings[0]) & (t < crossings[-1])
    return SheddingStats(periods, ptp, float(cd[m].mean()), float(crossings[0]), float(crossings[-1]))
