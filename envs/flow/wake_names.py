"""What a generated wake is called: the solver's numbers a name spells (`WakeSpec`), where the wake cache is, the
old file layout's names, and the hint a missing file gets.  Pure naming (no HDF5, no solver run), so that the
flow field's loader can say a missing wake's own command; `envs.flow.wakes` caches, generates and checks the files.
"""

from __future__ import annotations

import os
import re
import shlex
from dataclasses import dataclass
from pathlib import Path

from .cfd.solver import CylinderConfig

__all__ = ["DEFAULT_DOMAIN", "DEFAULT_WINDOW", "MLUPS_ONE_CORE", "MLUPS_SLOWEST", "SHIPPED", "SIMULATED_TIME",
           "WakeSpec", "generation_hint", "legacy_wake", "spec_of", "wake_cache"]

#: the shipped wake's name (`envs.navigation.flows.FLOWS`): the solver's defaults at Re = 400
SHIPPED = "cylinder_re400"
_DEFAULTS = CylinderConfig()
#: the solver's default domain (x_min, x_max, half_height) in D
DEFAULT_DOMAIN = (_DEFAULTS.x_min, _DEFAULTS.x_max, _DEFAULTS.half_height)
#: the solver's default stored window (x0, x1, y0, y1) in D (`envs.flow.cfd.generate.RecordingPlan.window`)
DEFAULT_WINDOW = (-2.5, 14.5, -6.5, 6.5)
#: the solver's speed on one core in million lattice updates a second: the median of the generations committed in
#: results/reynolds/generate_*.log (34-63 MLUPS on the project's 2-core machine, one thread each), and the slowest
MLUPS_ONE_CORE = 43.0
MLUPS_SLOWEST = 34.0
#: how long (D/U∞) the committed generations simulated before their wake was periodic and recorded: 79-175
SIMULATED_TIME = (80.0, 175.0)

_NUM = r"-?\d+(?:\.\d+)?"
_NAME = re.compile(rf"cylinder_re(?P<re>{_NUM})_n(?P<n>\d+)_d(?P<d>{_NUM}_{_NUM}_{_NUM})"
                   rf"(?:_w(?P<w>{_NUM}_{_NUM}_{_NUM}_{_NUM}))?(?:_u(?P<u>{_NUM}))?")


def _fmt(v: float) -> str:
    """A number as a name spells it: no exponent, no trailing zeros (16.0 -> "16", -2.5 -> "-2.5")."""
    s = f"{float(v):.6f}".rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


@dataclass(frozen=True)
class WakeSpec:
    """What makes a generated wake: the solver's numbers a name spells (`name`, `parse`)."""

    re: float
    diameter_cells: int = _DEFAULTS.diameter_cells
    domain: tuple[float, float, float] = DEFAULT_DOMAIN  # x_min, x_max, half_height in D
    window: tuple[float, float, float, float] = DEFAULT_WINDOW  # stored x0, x1, y0, y1 in D
    u_lattice: float = _DEFAULTS.u_lattice

    def __post_init__(self) -> None:
        domain, window = tuple(float(d) for d in self.domain), tuple(float(w) for w in self.window)
        if len(domain) != 3:
            raise ValueError(f"a domain is (x_min, x_max, half_height) in D, got {self.domain}")
        if len(window) != 4:
            raise ValueError(f"a window is (x0, x1, y0, y1) in D, got {self.window}")
        object.__setattr__(self, "re", float(self.re))
        object.__setattr__(self, "diameter_cells", int(self.diameter_cells))
        object.__setattr__(self, "domain", domain)
        object.__setattr__(self, "window", window)
        object.__setattr__(self, "u_lattice", float(self.u_lattice))

    @property
    def shipped(self) -> bool:
        """Whether these are the shipped wake's numbers (it is packaged, never generated)."""
        return self == WakeSpec(400.0)

    @property
    def name(self) -> str:
        """The canonical name: ``cylinder_re<Re>_n<cells>_d<x_min>_<x_max>_<half_height>``, then ``_w<window>``
        and ``_u<u_lattice>`` where they are not the default; ``cylinder_re400`` for the shipped wake."""
        if self.shipped:
            return SHIPPED
        name = f"cylinder_re{_fmt(self.re)}_n{self.diameter_cells}_d" + "_".join(map(_fmt, self.domain))
        if self.window != DEFAULT_WINDOW:
            name += "_w" + "_".join(map(_fmt, self.window))
        if self.u_lattice != _DEFAULTS.u_lattice:
            name += f"_u{_fmt(self.u_lattice)}"
        return name

    @classmethod
    def parse(cls, name: str) -> WakeSpec | None:
        """The numbers a wake name spells (``cylinder_re400`` is the shipped wake's); None if `name` is not one.
        Any spelling of the same numbers parses (``cylinder_re100.0_n32_d-16_22_16.0``); `name` is canonical."""
        name = str(name).strip()
        if name == SHIPPED:
            return cls(400.0)
        m = _NAME.fullmatch(name)
        if m is None:
            return None
        split = lambda s: tuple(float(v) for v in re.findall(_NUM, s))  # noqa: E731
        return cls(float(m["re"]), int(m["n"]), split(m["d"]), split(m["w"]) if m["w"] else DEFAULT_WINDOW,
                   float(m["u"]) if m["u"] else _DEFAULTS.u_lattice)

    def config(self) -> CylinderConfig:
        """The solver's configuration (raises ValueError for numbers the solver refuses)."""
        x_min, x_max, half_height = self.domain
        return CylinderConfig(re=self.re, diameter_cells=self.diameter_cells, u_lattice=self.u_lattice,
                              x_min=x_min, x_max=x_max, half_height=half_height)

    def solver_args(self) -> list[str]:
        """The arguments of ``python -m envs.flow.cfd`` that make this wake (all but ``--out``)."""
        args = ["--re", _fmt(self.re), "--diameter-cells", str(self.diameter_cells),
                "--domain", *map(_fmt, self.domain)]
        if self.window != DEFAULT_WINDOW:
            args += ["--window", *map(_fmt, self.window)]
        if self.u_lattice != _DEFAULTS.u_lattice:
            args += ["--u-lattice", _fmt(self.u_lattice)]
        return args

    def command(self, out: str | Path, threads: int | None = None) -> list[str]:
        """The solver command that writes this wake to `out` (``python`` for the interpreter)."""
        return ["python", "-m", "envs.flow.cfd", *self.solver_args(), "--out", str(out),
                *(["--threads", str(threads)] if threads else [])]

    def expected_minutes(self) -> tuple[float, float]:
        """(low, high) wall minutes of its generation on one core: its lattice over the shortest of `SIMULATED_TIME`
        at `MLUPS_ONE_CORE`, over the longest at `MLUPS_SLOWEST` (more threads are faster, though not in
        proportion: the solver is memory-bound)."""
        cfg = self.config()
        updates = cfg.nx * cfg.ny / cfg.dt  # lattice updates per D/U∞
        lo, hi = SIMULATED_TIME
        return updates * lo / (MLUPS_ONE_CORE * 1e6) / 60, updates * hi / (MLUPS_SLOWEST * 1e6) / 60


def wake_cache() -> Path:
    """Where generated wakes live: ``$NAVRL_WAKES``, else ``$NAVRL_CACHE/wakes``, else
    ``$XDG_CACHE_HOME/navrl/wakes``, else ``~/.cache/navrl/wakes`` (outside the repository: a wake is 10-50 MB)."""
    if os.environ.get("NAVRL_WAKES"):
        return Path(os.environ["NAVRL_WAKES"]).expanduser()
    if os.environ.get("NAVRL_CACHE"):
        return Path(os.environ["NAVRL_CACHE"]).expanduser() / "wakes"
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "navrl" / "wakes"


def spec_of(wake: WakeSpec | str) -> WakeSpec:
    """`wake` as a `WakeSpec`: itself, or the numbers its name spells (ValueError for a string that is not one)."""
    if isinstance(wake, WakeSpec):
        return wake
    spec = WakeSpec.parse(wake)
    if spec is None:
        raise ValueError(f"{wake!r} is not a wake name: a generated wake is named "
                         "cylinder_re<Re>_n<cells per D>_d<x_min>_<x_max>_<half_height>[_w<x0>_<x1>_<y0>_<y1>]"
                         "[_u<u_lattice>], e.g. cylinder_re100_n32_d-16_22_16")
    return spec


#: where wakes were kept before they had names: ``[.../domain<x_min>_<x_max>_<half_height>/]re<Re>_d<cells>.h5``
_LEGACY_FILE = re.compile(rf"re(?P<re>{_NUM})_d(?P<n>\d+)(?:_u(?P<u>{_NUM}))?\.(?:h5|ckpt)")
_LEGACY_DIR = re.compile(rf"domain(?P<d>{_NUM}_{_NUM}_{_NUM})")


def legacy_wake(path: str | Path) -> WakeSpec | None:
    """The wake a file path of the old layout named (``runs/wakes/domain-16_22_16/re100_d32.h5``), with the default
    window (that layout did not say the window: the large-area wake's was not the default); None for another path."""
    parts = str(path).replace("\\", "/").split("/")
    m = _LEGACY_FILE.fullmatch(parts[-1])
    if m is None:
        return None
    d = _LEGACY_DIR.fullmatch(parts[-2]) if len(parts) > 1 else None
    domain = tuple(float(v) for v in re.findall(_NUM, d["d"])) if d else DEFAULT_DOMAIN
    return WakeSpec(float(m["re"]), int(m["n"]), domain, u_lattice=float(m["u"]) if m["u"] else _DEFAULTS.u_lattice)


def generation_hint(path: str | Path) -> str:
    """What to do about a missing wake file: its own command and name when its file name says which wake it is
    (a wake name, or the old ``domain.../re<Re>_d<cells>.h5`` layout), else the solver's general form."""
    p = Path(path)
    spec = WakeSpec.parse(p.name[:-3] if p.name.endswith(".h5") else p.name) or legacy_wake(p)
    if spec is None:
        return ("generate one with `python -m envs.flow.cfd --re RE --diameter-cells 32 [--domain X_MIN X_MAX "
                f"HALF_HEIGHT] [--window X0 X1 Y0 Y1] --out {p}`, or name a wake instead of a path "
                "(e.g. flow='cylinder_re100_n32_d-16_22_16': generated on first use, envs.flow.wakes)")
    cmd = " ".join(shlex.quote(a) for a in spec.command(p))
    named = (f"it is the wake {spec.name}: name it (flow={spec.name!r}) and it is generated into "
             f"{wake_cache()} on first use, or generate this file with `{cmd}`")
    if legacy_wake(p) is not None and spec.window == DEFAULT_WINDOW:
        named += " (if it was stored over another window, add `--window X0 X1 Y0 Y1` and `_w...` to the name)"
    return named


