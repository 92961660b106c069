"""Every hyper-parameter of a training run: what every learner shares (`RunConfig`), V-RACER's (`VRACERConfig`),
the letter's V-RACER values (`LETTER_VRACER`) and the command line.

`parse_args` turns a config into a command line where each field is a flag; `--letter-vracer` switches the four
V-RACER values the defaults changed back to the letter's, `--smarties-2020` every V-RACER value to smarties'
defaults of 2020 (`smarties_2020`).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import ClassVar

import torch

from envs.navigation import TASKS, NavigationConfig, task_preset
from envs.navigation.sensors import observation_dim

__all__ = ["EVAL_SEED", "LETTER_VRACER", "PER_RUN_FIELDS", "RunConfig", "VRACERConfig", "check_stackable",
           "parse_args", "parse_seeds_args", "smarties_2020", "smarties_memory", "task_of"]

EVAL_SEED = 20_210_412  # distinct from every training seed; the same as recipes/evaluate.py


@dataclass
class RunConfig:
    """What every training run needs whatever learns it: the swimmer and task, collection, evaluation, logging,
    checkpoints and where it runs.  A learner's config adds its own hyper-parameters (`VRACERConfig` for V-RACER,
    the SAC and PPO recipes' configs); `ALGORITHM` names the learner in checkpoints and exported policies."""

    ALGORITHM: ClassVar[str] = ""

    # what is trained
    sensors: str = field(default="velocity", metadata={"help": "sensor set (see docs/environment.md, sensor sets)"})
    task: str = field(default="letter", metadata={"help": "task preset: letter (success within D/12), published "
                                                          "(the Nature Communications version: D/6) or double_gyre",
                                                  "choices": tuple(TASKS)})
    flow: str = field(default="", metadata={"help": "the flow: a name (cylinder_re400, double_gyre) or a navrl HDF5 "
                                                      "dataset path; empty: the task's own"})
    area: tuple[float, ...] = field(default=(), metadata={
        "help": "the navigation area x_min x_max y_min y_max in D instead of the task's (the flow must cover it); "
                "a swimmer that leaves it fails", "type": float})
    sensor_noise: float = field(default=0.0, metadata={"help": "σ of Gaussian noise on the flow sensors while "
                                                                 "training, × each channel's scale (U∞ for u, v; RMS "
                                                                 "ω for ω); evaluations stay noise-free"})
    episodes: int = field(default=20_000, metadata={"help": "training episodes"})
    max_minutes: float = field(default=0.0, metadata={"help": "stop once the run has trained this many minutes of "
                                                              "wall clock, over all its sessions (0: no limit)"})
    stop_at_success: float = field(default=0.0, metadata={"help": "stop after a periodic evaluation reaches this "
                                                                  "success rate, e.g. 0.95 (0: train the budget)"})
    seed: int = field(default=0, metadata={"help": "seed of the network, the memory's sampling and the envs"})
    # collection
    workers: int = field(default=1, metadata={"help": "collector processes; 0 collects in the training process"})
    envs_per_worker: int = field(default=64, metadata={"help": "swimmers simulated at once in each collector"})
    frames_per_batch: int = field(default=256, metadata={"help": "transitions per collected batch (all workers)"})
    sync_collector: bool = field(default=False, metadata={"help": "MultiSyncCollector instead of MultiAsync"})
    backend: str = field(default="local", metadata={"help": "collectors as local processes, or as Ray workers "
                                                            "(needs the extra: pip install -e .[ray])",
                                                    "choices": ("local", "ray")})
    ray_address: str = field(default="", metadata={"help": "Ray cluster to join (auto, <head-ip>:6379); empty: a "
                                                           "local Ray instance starts and stops with the run"})
    ray_connect_timeout: float = field(default=300.0, metadata={
        "help": "seconds the Ray driver and workers wait for every collector worker to join the weight sync (start "
                "its process, import torch, build its env, reach the rendezvous); TorchRL's own deadline is 60 s"})
    max_restarts: int = field(default=3, metadata={"help": "times the collectors (local processes or Ray workers) are "
                                                           "rebuilt after a worker dies; 0 stops the run at the first "
                                                           "death"})
    on_nonfinite: str = field(default="stop", metadata={
        "help": "a non-finite loss or gradient: stop the run (keeping the last good checkpoint), or skip that "
                "minibatch's step and count it (single runs only)", "choices": ("stop", "skip")})
    # evaluation, logging, checkpoints
    eval_every: int = field(default=2000, metadata={"help": "episodes between deterministic evaluations"})
    eval_episodes: int = field(default=500, metadata={"help": "episodes per periodic evaluation"})
    final_eval_episodes: int = field(default=2500, metadata={"help": "episodes of the final evaluation"})
    checkpoint_every: int = field(default=1000, metadata={"help": "episodes between checkpoints"})
    out_dir: str = field(default="runs", metadata={"help": "where runs are written"})
    name: str = field(default="", metadata={"help": "run name (default: <sensors>_seed<seed> for V-RACER, "
                                                    "<learner>_<sensors>_seed<seed> for the other learners, e.g. "
                                                    "sac_velocity_seed0)"})
    resume: bool = field(default=False, metadata={"help": "continue the run in <out_dir>/<name> from its checkpoint"})
    device: str = field(default="cpu", metadata={"help": "learner device (cpu or cuda)"})
    threads: int = field(default=1, metadata={"help": "torch threads of the learner (at most the machine's cores). 1: "
                                                     "on a 2-core machine a run went 22 %% faster with one than with "
                                                     "two, its collector's process on the other core "
                                                     "(benchmarks/bench_run_overhead.py --arms threads=1 threads=2)"})
    progress: bool = field(default=True, metadata={"help": "show a progress bar"})

    @property
    def run_name(self) -> str:
        """``--name``, or ``<sensors>_seed<seed>`` for V-RACER and ``<learner>_<sensors>_seed<seed>`` for any other
        learner: a SAC or PPO run beside V-RACER's of the same swimmer and seed gets its own directory (V-RACER's
        name is the one every study, result and document already uses)."""
        if self.name:
            return self.name
        prefix = f"{self.algorithm}_" if self.algorithm not in ("", "vracer") else ""
        return f"{prefix}{self.sensors}_seed{self.seed}"

    @property
    def algorithm(self) -> str:
        """The learner's name (``vracer``, ``sac``, ``ppo``), as checkpoints and exported policies record it."""
        return self.ALGORITHM

    def record(self) -> dict:
        """The config as ``config.json`` and checkpoints store it: every field, and the algorithm."""
        return {"algorithm": self.algorithm, **asdict(self)}


@dataclass
class VRACERConfig(RunConfig):
    """A V-RACER + ReF-ER run: `RunConfig` plus every hyper-parameter of the learner (algorithm.md).

    Defaults: the letter's task and network, with four V-RACER values tuned so that a velocity swimmer trains in
    about half an hour on two CPU cores (lr, N, N_min and F; see docs/training.md).  `--letter-vracer` restores
    the letter's values (`LETTER_VRACER`) for all four.
    """

    ALGORITHM: ClassVar[str] = "vracer"

    batch_size: int = field(default=256, metadata={"help": "B, minibatch of distinct replayed steps"})
    frames_per_gradient_step: float = field(default=2.0, metadata={"help": "F, observed transitions per step "
                                                                              "(letter: 1, see --letter-vracer)"})
    memory_size: int = field(default=2**16, metadata={"help": "N, replay memory capacity in steps (letter: 2^18)"})
    warmup_frames: int = field(default=2**13, metadata={"help": "N_min, memory size before the first step "
                                                                 "(letter: 2^15)"})
    lr: float = field(default=5e-4, metadata={"help": "Adam learning rate, annealed as lr / (1 + A k) "
                                                      "(letter: 1e-4)"})
    gamma: float = field(default=0.995, metadata={"help": "discount"})
    clip: float = field(default=4.0, metadata={"help": "C, ReF-ER's clip: the trust region c_max(k) = 1 + C / "
                                                       "(1 + A k)"})
    far_tolerance: float = field(default=0.1, metadata={"help": "D, target far-policy fraction"})
    anneal: float = field(default=5e-7, metadata={"help": "A, annealing of c_max and lr"})
    anneal_clip: bool = field(default=True, metadata={"help": "anneal ReF-ER's trust region as c_max(k) = 1 + C / "
                                                              "(1 + A k) (the paper); off: constant 1 + C (smarties "
                                                              "2020)"})
    kl_direction: str = field(default="behavior_current", metadata={"help": "behavior_current (paper) or "
                                                                           "current_behavior (smarties)",
                                                                   "choices": ("behavior_current", "current_behavior")})
    penalty: str = field(default="paper", metadata={"help": "how beta weighs the KL penalty: paper (1 - beta) or "
                                                            "smarties (1 - beta) / beta", "choices": ("paper",
                                                                                                       "smarties")})
    initial_beta: float = field(default=1.0, metadata={"help": "ReF-ER's beta at the first gradient step (smarties: "
                                                               "1e-4)"})
    beta_rate: float = field(default=0.0, metadata={"help": "eta of beta's update (0: the learning rate, the paper; "
                                                            "smarties: 0.1 B / N)"})
    standardisation: str = field(default="rms", metadata={
        "help": "rewards and states: rms (rewards x 1/RMS, exact every 1,000 steps; states moved at rate 1e-3) or "
                "smarties (rewards centred and scaled, (r - mu)/sigma; both exact over the first full memory, then "
                "moved every 1,000 steps at rate min(1, 10 lr_k))", "choices": ("rms", "smarties")})
    timeouts: str = field(default="bootstrap", metadata={
        "help": "a timed-out episode's last state: bootstrap V(s_T) (smarties' sendLastState) or terminal, value 0 "
                "(sendTermState)", "choices": ("bootstrap", "terminal")})
    hidden: tuple[int, ...] = field(default=(128, 128), metadata={"help": "hidden layer widths"})
    activation: str = field(default="softsign", metadata={"help": "softsign (paper era) or tanh"})
    init_std: float = field(default=math.sqrt(0.2), metadata={"help": "initial policy std"})
    compile: bool = field(default=True, metadata={
        "help": "torch.compile the learner: on the CPU each gradient step, from the minibatch gather to the memory "
                "update, is one compiled graph, several steps a graph (navrl.vracer.fused_step.FusedVRACERStep); "
                "the first run on a machine compiles for about a minute, later runs read the compile cache; on other "
                "devices, and for stacked runs, the loss and memory kernels are compiled. --no-compile: eager steps "
                "(slower)"})

    def net_kwargs(self) -> dict:
        return {"hidden": tuple(self.hidden), "activation": self.activation, "init_scale": self.init_std}


def task_of(cfg: RunConfig) -> NavigationConfig:
    """The task a run trains on: its preset (`--task`) with its flow (`--flow`) and area (`--area`) if given."""
    overrides = {**({"flow": cfg.flow} if cfg.flow else {}), **({"area": tuple(cfg.area)} if cfg.area else {})}
    if cfg.area and len(cfg.area) != 4:
        raise ValueError(f"--area takes x_min x_max y_min y_max, got {tuple(cfg.area)}")
    return task_preset(cfg.task, **overrides)


#: the letter's (paper-era smarties) V-RACER values, one flag away from the defaults: `--letter-vracer`
LETTER_VRACER = {"lr": 1e-4, "memory_size": 2**18, "frames_per_gradient_step": 1.0, "batch_size": 256,
         "warmup_frames": 2**15}


def smarties_memory(obs_dim: int, action_dim: int = 1) -> int:
    """smarties' default memory N = floor(2^14 sqrt(dim S + dim A)) (52b615d, `Settings/HyperParameters.h`
    maxTotObsNum): 28,377 transitions for two observed numbers and one action, 36,635 for four."""
    return int(2**14 * math.sqrt(obs_dim + action_dim))


def smarties_2020(sensors: str, action_dim: int = 1) -> dict:
    """smarties' V-RACER defaults as of 52b615d (2020-07-16), for a swimmer with sensor set `sensors`: what a run
    of that year got for every value its settings file left out (the study's is not public; smarties' own
    `settings/VRACER.json` sets only the learner and A = 5e-7).  `--smarties-2020`; docs/algorithm.md,
    "smarties' 2020 defaults", gives the source line of each value and what still differs.

    N and N_min = N follow from the observation's size (`smarties_memory`); C = sqrt(dim A / 2); beta's rate
    0.1 B / N (smarties divides by max(N, stored steps), which exceeds N by less than an episode)."""
    n = smarties_memory(observation_dim(sensors), action_dim)
    batch = 256
    return {"lr": 1e-4, "memory_size": n, "warmup_frames": n, "frames_per_gradient_step": 1.0, "batch_size": batch,
            "gamma": 0.995, "clip": math.sqrt(action_dim / 2.0), "far_tolerance": 0.1, "anneal": 5e-7,
            "anneal_clip": False, "kl_direction": "current_behavior", "penalty": "smarties", "initial_beta": 1e-4,
            "beta_rate": 0.1 * batch / n, "hidden": (128, 128), "activation": "softsign", "init_std": math.sqrt(0.2),
            "standardisation": "smarties"}


#: config fields that may differ between stacked runs; every other field (network, every learner
#: hyper-parameter, collection sizes) must be equal, since the runs share one stacked network and learner step.
#: ``sensors`` may differ between sensor sets of one observation size (vorticity and velocity: 4 values), since
#: each run has its own env and collector and the network and memories only see the size
PER_RUN_FIELDS = frozenset({"seed", "episodes", "name", "out_dir", "resume", "eval_every", "eval_episodes",
                            "final_eval_episodes", "checkpoint_every", "progress", "sensors"})


def check_stackable(configs: list[RunConfig]) -> None:
    """Raise a clear error unless the configs can train as one stack (see `PER_RUN_FIELDS`): V-RACER's
    (`navrl.experiment.stacked_runs`) or SAC's (``recipes/sac/sac_learner.py``)."""
    if not configs:
        raise ValueError("train_many needs at least one config")
    first = asdict(configs[0])
    for cfg in configs:
        differ = sorted(k for k, v in asdict(cfg).items() if k not in PER_RUN_FIELDS and v != first[k])
        if differ:
            raise ValueError(f"stacked runs must share {', '.join(differ)} (only {sorted(PER_RUN_FIELDS)} may "
                             f"differ): {cfg.run_name} differs from {configs[0].run_name}")
        if cfg.workers != 0 or getattr(cfg, "backend", "local") != "local":
            raise ValueError("stacked runs collect in-process (their results equal train(cfg) with workers=0): "
                             "set workers=0 and the local backend")
        if observation_dim(cfg.sensors) != observation_dim(configs[0].sensors):
            raise ValueError(f"stacked runs need one observation size: {cfg.sensors} gives "
                             f"{observation_dim(cfg.sensors)} values, {configs[0].sensors} "
                             f"{observation_dim(configs[0].sensors)}; train them in separate stacks")
        if cfg.on_nonfinite != "stop":
            raise ValueError("stacked runs step together and stop at a non-finite step (on_nonfinite='stop'); "
                             "train a run alone to skip such minibatches")
        if torch.device(cfg.device).type != "cpu":
            raise ValueError(f"stacked runs train on the CPU (device={cfg.device!r} is not supported yet: the "
                             "per-run acting views and the memory arena are host-side); use train(cfg) per run")
    names = [str(Path(c.out_dir) / c.run_name) for c in configs]
    if len(set(names)) != len(names):
        raise ValueError(f"two stacked runs would write to the same directory: {names}")


def parse_args(defaults: RunConfig, argv: list[str] | None = None, description: str | None = None) -> RunConfig:
    """A command line with one flag per field of `defaults`' config class, defaulting to `defaults`.

    For V-RACER (`VRACERConfig`) `--letter-vracer` switches the algorithm's hyper-parameters to the letter's values
    (`LETTER_VRACER`); flags given explicitly still win.
    """
    return _parse(defaults, argv, description, seeds=False)[0]


def parse_seeds_args(defaults: RunConfig, argv: list[str] | None = None, description: str | None = None
                     ) -> list[RunConfig]:
    """`parse_args` plus ``--seeds S [S ...]``: one config per seed, to train as one stack in one process (each
    collecting in-process, so ``workers`` is 0 and ``--workers`` is ignored); without it, the one config."""
    cfg, seeds = _parse(defaults, argv, description, seeds=True)
    if not seeds:
        return [cfg]
    if len(set(seeds)) != len(seeds):
        raise SystemExit(f"error: --seeds lists a seed twice: {' '.join(map(str, seeds))}")
    if cfg.seed != defaults.seed:
        raise SystemExit("error: --seed and --seeds both given: --seeds lists every run's seed")
    if cfg.name:
        raise SystemExit("error: --name names one run; with --seeds each run takes its default name "
                         f"({dataclasses.replace(cfg, name='', seed=seeds[0]).run_name}, ...): drop --name")
    configs = [dataclasses.replace(cfg, seed=int(s), workers=0) for s in seeds]
    try:
        check_stackable(configs)
    except ValueError as err:
        raise SystemExit(f"error: --seeds: {err}") from None
    return configs


def _parse(defaults: RunConfig, argv: list[str] | None, description: str | None, seeds: bool
           ) -> tuple[RunConfig, list[int] | None]:
    p = argparse.ArgumentParser(description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    vracer = isinstance(defaults, VRACERConfig)
    if vracer:
        group = p.add_mutually_exclusive_group()
        group.add_argument("--letter-vracer", action="store_true",
                           help="use the letter's V-RACER values: "
                           + ", ".join(f"{k}={v:g}" for k, v in LETTER_VRACER.items()))
        group.add_argument("--smarties-2020", action="store_true",
                           help="use smarties' V-RACER defaults of 2020 (52b615d) for the sensor set: N = N_min = "
                                "2^14 sqrt(dim S + dim A), C = 0.71 constant, lr 1e-4, F 1, beta from 1e-4 with "
                                "the (1 - beta)/beta penalty, D_KL(pi || mu), centred rewards (see "
                                "navrl.experiment.config.smarties_2020)")
    if seeds:
        p.add_argument("--seeds", type=int, nargs="+", default=None, metavar="SEED",
                       help="train these seeds together, stacked in this process (one gradient step for all; each "
                            "run collects in-process, --workers is ignored); default: the one --seed")
    for f in dataclasses.fields(defaults):
        flag = "--" + f.name.replace("_", "-")
        value = getattr(defaults, f.name)
        if isinstance(value, bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=value, help=f.metadata["help"])
        elif isinstance(value, tuple):
            p.add_argument(flag, type=f.metadata.get("type", int), nargs="*" if not value else "+",
                           default=list(value), help=f.metadata["help"])
        else:
            p.add_argument(flag, type=type(value), default=value, help=f.metadata["help"],
                           choices=f.metadata.get("choices"))
    args = p.parse_args(argv)
    if vracer and (args.letter_vracer or args.smarties_2020):
        preset = LETTER_VRACER if args.letter_vracer else smarties_2020(args.sensors)
        p.set_defaults(**{k: (list(v) if isinstance(v, tuple) else v) for k, v in preset.items()})
        args = p.parse_args(argv)
    values = {k: (tuple(v) if isinstance(v, list) else v) for k, v in vars(args).items()
              if k not in ("letter_vracer", "smarties_2020", "seeds")}
    return dataclasses.replace(defaults, **values), getattr(args, "seeds", None)
