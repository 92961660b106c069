"""Train K runs in one process: `train_many(configs)` is `train(cfg)` for each config, stacked.

Read it beside `navrl.experiment.single_run.train`; the story is the same and every piece that can be is the same object:

* each run keeps its own env and in-process TorchRL `Collector` (seeded as its single run), its own
  `ReFERReplayBuffer` (sampler generator, reward scale, normaliser statistics, beta, c_max, far fraction), its
  own `EpisodeRecord`, TensorBoard writer, periodic evaluations, checkpoint and outputs;
* each run's exploration noise comes from its own copy of the global torch RNG stream (`RunRNG`, swapped in
  around its collection), initialised exactly as `train` leaves it after building the network;
* the networks, Adam and the per-step memory kernels are stacked (`StackedVRACER`): one gradient step advances
  every run that owes one, and a run that reached its episode budget freezes while the others go on.

With `compile=False` the runs equal separate `train(cfg)` runs with `workers=0` bit for bit on this CPU (see
`tests/test_multirun.py`); with `compile=True` both sides are compiled differently and agree to floating-point
noise.  Checkpoints are per run and in `train`'s format, so a stacked run resumes stacked or alone, and a
single run's checkpoint resumes inside a stack.
"""

from __future__ import annotations

import dataclasses
import json
import random
import time
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tqdm import tqdm

from envs.navigation import CylinderNavigationEnv, NavigationConfig, task_preset, task_record
from envs.navigation.sensors import resolve_sensors
from navrl.experiment.checkpoint import load_checkpoint, save_checkpoint
from navrl.experiment.config import SwimmerConfig
from navrl.experiment.export import export_policy, policy_payload
from navrl.experiment.factories import finished_episodes, make_collector
from navrl.experiment.monitor import EpisodeRecord, ResumableTensorboardLogger
from navrl.experiment.run import check_resumed_task, final_evaluation, log_periodic_evaluation
from navrl.vracer.arena import ArenaEpisodeStorage, MemoryArena
from navrl.vracer.learner import gradient_steps_owed
from navrl.vracer.loss import VRACERLoss
from navrl.vracer.networks import actor_critic_modules, make_actor_critic
from navrl.vracer.replay import ReFERReplayBuffer
from navrl.vracer.stacked_learner import StackedVRACER
from navrl.vracer.stacked_net import StackedActorCritic

__all__ = ["PER_RUN_FIELDS", "MultiRunTrainer", "RunRNG", "check_stackable", "configs_for_seeds", "observation_dim",
           "train_many"]

#: config fields that may differ between stacked runs; every other field (network, every learner
#: hyper-parameter, collection sizes) must be equal, since the runs share one stacked network and learner step.
#: ``sensors`` may differ between sensor sets of one observation size (vorticity and velocity: 4 values), since
#: each run has its own env and collector and the network and memories only see the size
PER_RUN_FIELDS = frozenset({"seed", "episodes", "name", "out_dir", "resume", "eval_every", "eval_episodes",
                            "final_eval_episodes", "checkpoint_every", "progress", "sensors"})


def observation_dim(sensors: str) -> int:
    """Size of the observation of a named sensor set (what the network's input and the memory rows hold)."""
    return sum(s.dim for s in resolve_sensors(sensors))


def check_stackable(configs: list[SwimmerConfig]) -> None:
    """Raise a clear error unless the configs can train as one stack (see `PER_RUN_FIELDS`)."""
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
        if torch.device(cfg.device).type != "cpu":
            raise ValueError(f"stacked runs train on the CPU (device={cfg.device!r} is not supported yet: the "
                             "per-run acting views and the memory arena are host-side); use train(cfg) per run")
    names = [str(Path(c.out_dir) / c.run_name) for c in configs]
    if len(set(names)) != len(names):
        raise ValueError(f"two stacked runs would write to the same directory: {names}")


class RunRNG:
    """One run's global-torch-RNG stream, swapped in around what the run draws from it (its policy's exploration
    noise while collecting), so that K runs in one process draw exactly what K processes would."""

    def __init__(self, state: torch.Tensor):
        self.state = state

    def __enter__(self) -> RunRNG:
        self._outer = torch.get_rng_state()
        torch.set_rng_state(self.state)
        return self

    def __exit__(self, *exc) -> None:
        self.state = torch.get_rng_state()
        torch.set_rng_state(self._outer)


@dataclass
class _Run:
    """Everything one stacked run owns (what `train` keeps in local variables)."""

    cfg: SwimmerConfig
    index: int
    run_dir: Path
    rng: RunRNG
    resumes: int = 0
    diagnostics_logged: bool = False  # the first step's diagnostics are logged at once, as in `train`
    buffer: ReFERReplayBuffer | None = None
    policy: object = None
    collector: object = None
    iterator: object = None
    record: EpisodeRecord = field(default_factory=lambda: EpisodeRecord(window=201))
    logger: ResumableTensorboardLogger | None = None
    eval_env: CylinderNavigationEnv | None = None
    frames: int = 0
    steps_done: int = 0
    frames0: int = 0
    steps0: int = 0
    owed: int = 0
    logged_until: int = 0
    next_eval: int = 0
    next_ckpt: int = 0
    last: tuple[dict, int] | None = None
    finished: bool = False
    summary: dict | None = None

    @property
    def ckpt_path(self) -> Path:
        return self.run_dir / "checkpoint.pt"


def train_many(configs: list[SwimmerConfig], progress: bool | None = None, position: int = 0) -> list[dict]:
    """Train the runs of `configs` (one network and learner set-up, sensor sets of one
    observation size: see `check_stackable`) together; returns each run's summary,
    in order, as `train` returns and writes it (plus the stacking details).  `position`: the progress bar's line
    (processes training side by side, `navrl.experiment.schedule`)."""
    return MultiRunTrainer(configs, progress=progress, position=position).train()


class MultiRunTrainer:
    """The state and loop of `train_many`, split so that benchmarks and tests can drive its phases.

    `train()` repeats, until every run reached its episode budget: `collect()` (one batch per live run, stored in
    its memory), `learn()` (the gradient steps each run owes, stacked), `after_batch()` (logging, periodic
    evaluation, checkpoints, freezing finished runs).
    """

    def __init__(self, configs: list[SwimmerConfig], progress: bool | None = None, position: int = 0):
        configs = list(configs)
        check_stackable(configs)
        self.configs = configs
        cfg0 = configs[0]
        torch.set_num_threads(cfg0.threads)
        self.task = task = task_preset(cfg0.task)
        self._outer_rng = torch.get_rng_state()
        self.show = any(c.progress for c in configs) if progress is None else progress
        self.position = position

        # 1. each run's network, initialised from its seed exactly as `train` does, then stacked
        self.runs: list[_Run] = []
        nets = []
        for k, cfg in enumerate(configs):
            run_dir = Path(cfg.out_dir) / cfg.run_name
            if run_dir.exists() and any(run_dir.iterdir()) and not cfg.resume:
                raise FileExistsError(f"{run_dir} holds a run; pass resume=True to continue it or another name")
            torch.manual_seed(cfg.seed)
            probe = CylinderNavigationEnv(1, sensors=cfg.sensors)
            ac = make_actor_critic(probe.swimmers.obs_dim, 1, **cfg.net_kwargs())
            nets.append(ac.net.to(cfg.device))
            self.runs.append(_Run(cfg, k, run_dir, RunRNG(torch.get_rng_state())))
        torch.set_rng_state(self._outer_rng)
        self.stack = stack = StackedActorCritic(nets)
        self.arena = arena = MemoryArena(len(self.runs))

        # 2. each run's memory (in the arena) and acting views; 3. the stacked learner
        for r in self.runs:
            cfg, k = r.cfg, r.index
            r.policy, value = actor_critic_modules(stack.run_view(k))
            r.buffer = ReFERReplayBuffer(
                capacity=cfg.memory_size, batch_size=cfg.batch_size, max_episode_steps=task.max_steps,
                gamma=cfg.gamma, clip=cfg.c_max, anneal=cfg.anneal, tolerance=cfg.far_tolerance, eta=cfg.lr,
                value_network=value, obs_normalizer=stack.normalizer(k), seed=cfg.seed, compile=False,
                storage_cls=partial(ArenaEpisodeStorage, arena=arena, run=k),
            )
        self.learner = StackedVRACER(stack, [r.buffer for r in self.runs], arena, batch_size=cfg0.batch_size,
                                     lr=cfg0.lr, lr_anneal=cfg0.anneal, kl_direction=cfg0.kl_direction,
                                     compile=cfg0.compile)

        # resume: everything but the envs' episodes in flight, which restart (as in `train`)
        for r in self.runs:
            if r.cfg.resume and r.ckpt_path.exists():
                state = load_checkpoint(r.ckpt_path, kind="training")
                check_resumed_task(state, r.cfg, r.ckpt_path)
                _load_run(r, state, stack, self.learner)
            r.run_dir.mkdir(parents=True, exist_ok=True)
            start = r.record.count
            r.logger = ResumableTensorboardLogger(r.cfg.run_name, log_dir=r.cfg.out_dir + "/tensorboard",
                                                  purge_step=start + 1 if r.resumes else None)
            if not r.resumes:
                (r.run_dir / "config.json").write_text(json.dumps(asdict(r.cfg), indent=2))
            with r.rng:  # the collector is built where `train` builds it in the run's RNG stream
                r.collector = make_collector(r.cfg, r.policy, seed=r.cfg.seed + 7919 * r.resumes)
            r.iterator = iter(r.collector)
            r.eval_env = CylinderNavigationEnv(r.cfg.eval_episodes, sensors=r.cfg.sensors, device=r.cfg.device,
                                               config=task)
            r.frames0, r.steps0 = r.frames, r.steps_done
            r.next_eval = (start // r.cfg.eval_every + 1) * r.cfg.eval_every
            r.next_ckpt = (start // r.cfg.checkpoint_every + 1) * r.cfg.checkpoint_every
        self.model_steps = 0
        self.t0 = time.perf_counter()
        self.timing = {"collect": 0.0, "learn": 0.0, "after_batch": 0.0}  # wall seconds per phase, for the record

    @property
    def live(self) -> list[_Run]:
        return [r for r in self.runs if not r.finished]

    # -- the three phases of one iteration ------------------------------------------------------------------
    def collect(self) -> None:
        """One collected batch per live run, recorded and stored; sets the gradient steps each run owes."""
        for r in self.live:
            with r.rng:
                data: TensorDictBase = next(r.iterator)
            r.logged_until = r.record.count
            self.bar_update(r.record.add(**finished_episodes(data)))
            r.buffer.extend(data)
            r.frames += data.numel()
            r.buffer.pop_completed_returns()
            r.owed = gradient_steps_owed(r.buffer, r.frames, r.steps_done, r.cfg.warmup_frames,
                                         r.cfg.frames_per_gradient_step)

    def learn(self) -> int:
        """The owed gradient steps, stacked: step i advances every live run owing more than i.  Returns the
        number of stacked steps."""
        live = self.live
        steps = max((r.owed for r in live), default=0)
        for i in range(steps):
            stepping = [r for r in live if r.owed > i]
            out = self.learner.step([r.index for r in stepping])
            self.model_steps += len(stepping)
            for j, r in enumerate(stepping):
                r.steps_done += 1
                r.last = (out, j)
        for r in live:
            r.owed = 0
        return steps

    def after_batch(self, log_diagnostics: bool = False) -> None:
        """What `train` does after a batch's steps: weights to the collector, logs, periodic evaluation,
        checkpoint, and the end of each run that reached its budget."""
        elapsed = time.perf_counter() - self.t0
        for r in self.live:
            r.collector.update_policy_weights_()
            r.record.log(r.logger, since=r.logged_until)
            if r.last is not None and (log_diagnostics or not r.diagnostics_logged):
                _log_diagnostics(r, self.learner, elapsed, self.model_steps)
                r.diagnostics_logged = True
            if r.record.count >= r.next_eval:
                log_periodic_evaluation(r.logger, r.eval_env, r.policy, r.cfg.sensors, r.cfg.eval_episodes,
                                        self.task, r.record.count)
                r.next_eval += r.cfg.eval_every
            if r.record.count >= r.next_ckpt:
                _save_run(r, self.stack, self.learner, self.task)
                r.next_ckpt += r.cfg.checkpoint_every
            if r.record.count >= r.cfg.episodes:
                _finish(r, self.stack, self.learner, self.task, self.t0, self.timing)

    # -- the loop -------------------------------------------------------------------------------------------
    def bar_update(self, n: int) -> None:
        if getattr(self, "_bar", None) is not None:
            self._bar.update(n)

    def train(self) -> list[dict]:
        """Run every run to its episode budget; returns the summaries (also in each run's summary.json)."""
        self.t0 = last_log = time.perf_counter()
        self._bar = tqdm(total=sum(c.episodes for c in self.configs),
                         initial=sum(min(r.record.count, r.cfg.episodes) for r in self.runs), unit="ep",
                         disable=not self.show, position=self.position, dynamic_ncols=True,
                         desc="+".join(dict.fromkeys(c.sensors for c in self.configs)) + f" x{len(self.runs)}")
        try:
            for r in self.runs:
                if r.record.count >= r.cfg.episodes:  # resumed at its budget: only the outputs are missing
                    _finish(r, self.stack, self.learner, self.task, self.t0, self.timing)
            while self.live:
                t = time.perf_counter()
                self.collect()
                t1 = time.perf_counter()
                self.learn()
                now = time.perf_counter()
                log_now = now - last_log > 5.0
                self.after_batch(log_diagnostics=log_now)
                t2 = time.perf_counter()
                self.timing["collect"] += t1 - t
                self.timing["learn"] += now - t1
                self.timing["after_batch"] += t2 - now
                if log_now:
                    last_log = now
                    self._bar.set_postfix(steps_per_s=f"{self.model_steps / (now - self.t0):.0f}",
                                          live=len(self.live))
        finally:
            self._bar.close()
            self._bar = None
            self.close()
        return [r.summary for r in self.runs]

    def close(self) -> None:
        """Shut the live runs' collectors down and give the process its RNG state back."""
        for r in self.live:
            if r.collector is not None:
                r.collector.shutdown()
                r.collector = None
        torch.set_rng_state(self._outer_rng)


# ---------------------------------------------------------------------------------------------------- per-run chores
def _log_diagnostics(r: _Run, learner: StackedVRACER, elapsed: float, model_steps: int) -> None:
    """The scalars `navrl.experiment.config.log_diagnostics` writes for a single run, from run `r`'s slice of the last step."""
    out, j = r.last
    buffer, step = r.buffer, r.record.count
    scalars = {f"loss/{k}": float(out[k][j]) for k in ("loss_policy", "loss_value", "loss_kl")}
    for key in ("importance_weight", "far_fraction", "kl", "value_error", "policy_scale"):
        scalars[f"refer/{key}"] = float(out[key][j])
    scalars.update({
        "refer/beta": buffer.beta, "refer/c_max": buffer.c_max, "refer/far_fraction_memory": buffer.far_fraction,
        "train/lr": learner.optimizer.lr[r.index], "train/gradient_steps": r.steps_done, "train/frames": r.frames,
        "speed/env_frames_per_s": (r.frames - r.frames0) / elapsed,
        "speed/gradient_steps_per_s": (r.steps_done - r.steps0) / elapsed,
        "speed/stacked_gradient_steps_per_s": model_steps / elapsed,
    })
    for k, v in scalars.items():
        r.logger.log_scalar(k, v, step=step)


def _checkpoint_payload(r: _Run, stack: StackedActorCritic, learner: StackedVRACER, task: NavigationConfig) -> dict:
    """Run `r` in `train`'s checkpoint format (its `VRACERTrainer.state_dict` with a `torch.optim.Adam` state)."""
    cfg = r.cfg
    net = stack.net(r.index, **cfg.net_kwargs())
    trainer = {"buffer": r.buffer.state_dict(), "loss": VRACERLoss(net).state_dict(),
               "optimizer": learner.optimizer.run_state_dict(r.index), "frames": r.frames,
               "steps_done": r.steps_done, "base_lr": [float(cfg.lr)]}
    return {"policy": policy_payload(net, cfg.net_kwargs(), cfg.sensors, task), "trainer": trainer,
            "record": r.record.state_dict(), "rng": {"torch": r.rng.state.clone(), "python": random.getstate()},
            "resumes": r.resumes, "config": asdict(cfg), "stacked": True}


def _save_run(r: _Run, stack: StackedActorCritic, learner: StackedVRACER, task: NavigationConfig) -> None:
    save_checkpoint(r.ckpt_path, _checkpoint_payload(r, stack, learner, task), kind="training")


def _load_run(r: _Run, state: dict, stack: StackedActorCritic, learner: StackedVRACER) -> None:
    """Load a run's checkpoint (written by `train` or by `train_many`) into its slice of the stack."""
    stack.load_run_state_dict(r.index, state["policy"]["net"])
    trainer = state["trainer"]
    r.buffer.load_state_dict(trainer["buffer"])
    learner.optimizer.load_run_state_dict(r.index, trainer["optimizer"])
    r.frames, r.steps_done = int(trainer["frames"]), int(trainer["steps_done"])
    r.record.load_state_dict(state["record"])
    r.rng.state = state["rng"]["torch"].clone()
    r.resumes = int(state["resumes"]) + 1


def _finish(r: _Run, stack: StackedActorCritic, learner: StackedVRACER, task: NavigationConfig, t0: float,
            timing: dict | None = None) -> None:
    """Freeze run `r` at its budget and write what `train` writes at the end: checkpoint, policy, final
    evaluation, figures, summary."""
    r.finished = True
    if r.collector is not None:
        r.collector.shutdown()
        r.collector = None
    wall = time.perf_counter() - t0
    cfg = r.cfg
    _save_run(r, stack, learner, task)
    export_policy(r.run_dir / "policy.pt", stack.net(r.index, **cfg.net_kwargs()), cfg.net_kwargs(), cfg.sensors,
                  task)
    res = final_evaluation(cfg, r.run_dir, r.policy, r.record, r.logger, task)
    r.summary = {
        "run": cfg.run_name, "sensors": cfg.sensors, "task": task_record(task), "seed": cfg.seed,
        "episodes": r.record.count,
        "frames": r.frames, "gradient_steps": r.steps_done, "wall_seconds_this_session": wall,
        "frames_per_second": (r.frames - r.frames0) / wall,
        "gradient_steps_per_second": (r.steps_done - r.steps0) / wall, "resumes": r.resumes,
        "backend": getattr(cfg, "backend", "local"), "stacked_runs": stack.runs, "evaluation": res.summary(),
    }
    if timing is not None:
        r.summary["stacked_phase_seconds"] = dict(timing)
    (r.run_dir / "summary.json").write_text(json.dumps(r.summary, indent=2))
    r.logger.experiment.flush()


def configs_for_seeds(base: SwimmerConfig, seeds: list[int], **overrides) -> list[SwimmerConfig]:
    """One config per seed from `base` (with `overrides`), collecting in-process as stacked runs do."""
    return [dataclasses.replace(base, seed=int(s), workers=0, **overrides) for s in seeds]
