"""What a person watches during training: TensorBoard scalars and figures, and the per-episode record.

`tensorboard --logdir runs` shows the curves. A resumed run reopens its event files with a purge step, so
TensorBoard drops whatever the killed run logged after its last checkpoint: no gaps, no duplicated steps.
All scalars share one step axis: the number of training episodes finished so far.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager, suppress

import torch
from tensordict import TensorDictBase
from torchrl.record.loggers import TensorboardLogger

from envs.navigation import FAILURE_NAMES


def finished_episodes(data: TensorDictBase) -> dict[str, torch.Tensor]:
    """Return, success, outcome and trip time of the episodes that ended in a collected batch (what
    `EpisodeRecord.add` takes).  Here, beside the record, and not with the learners' factories: the run layer
    (`navrl.experiment.run`) reads it and must not import an algorithm."""
    done = data.get(("next", "done")).reshape(-1)
    nxt = data.get("next")
    pick = lambda key: nxt.get(key).reshape(-1)[done]  # noqa: E731
    return {"returns": pick("episode_reward"), "success": pick("success"), "failure": pick("failure"),
            "trip_time": pick("trip_time")}


class ResumableTensorboardLogger(TensorboardLogger):
    """TorchRL's TensorBoard logger that can reopen a run at a step (SummaryWriter's `purge_step`)."""

    def __init__(self, exp_name: str, log_dir: str = "runs", purge_step: int | None = None) -> None:
        self._purge_step = purge_step
        super().__init__(exp_name=exp_name, log_dir=log_dir)

    def _create_experiment(self):
        import os

        from torch.utils.tensorboard import SummaryWriter

        return SummaryWriter(log_dir=str(os.path.join(self.log_dir, self.exp_name)), purge_step=self._purge_step)

    def log_figure(self, tag: str, figure, step: int) -> None:
        """A matplotlib figure as an image, drawn at 90 dpi by Agg (as ``savefig(dpi=90)`` would draw it, without
        the PNG encoding and decoding in between: TensorBoard encodes the image itself)."""
        import matplotlib.pyplot as plt
        import numpy as np
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        figure.set_dpi(90)
        canvas = FigureCanvasAgg(figure)
        canvas.draw()
        image = np.asarray(canvas.buffer_rgba())[..., :3].copy()
        plt.close(figure)
        self.experiment.add_image(tag, image, global_step=step, dataformats="HWC")


#: what the progress bar says while torch.compile works
COMPILE_NOTICE = "compiling: about a minute the first time on a machine, cached after"


@contextmanager
def compile_notice(bar) -> Iterator[None]:
    """While ``torch.compile`` compiles inside the block, the tqdm ``bar``'s postfix says so, then comes back.

    A run's first gradient steps compile the fused V-RACER step: about a minute on two cores when inductor's cache
    has no copy (the first run on a machine, or after the step's code changed), a few seconds when it has. Without
    a word the bar stands still at its last rate all that time, and a first run looks hung. Dynamo's compile start
    and end callbacks carry the notice (dynamo calls them for the outermost compile only, and the end one also
    when the compile fails). A disabled bar (``--no-progress``), a bar already inside a notice, or a torch without
    the callbacks shows nothing more; a bar that cannot be written to never fails a compile.
    """
    try:
        from torch._dynamo.callback import callback_handler
    except ImportError:  # another torch: no notice, nothing else changes
        callback_handler = None
    if bar.disable or callback_handler is None or getattr(bar, "_navrl_compile_notice", False):
        yield
        return
    saved: list[str] = []

    def start(_args=None) -> None:
        with suppress(Exception):  # the bar's stream closed, say: the compile goes on without the notice
            saved.append(bar.postfix)
            bar.set_postfix_str(COMPILE_NOTICE, refresh=True)

    def end(_args=None) -> None:
        with suppress(Exception):
            if saved:
                bar.postfix = saved.pop()
                bar.refresh()

    bar._navrl_compile_notice = True
    callback_handler.register_start_callback(start)
    callback_handler.register_end_callback(end)
    try:
        yield
    finally:
        bar._navrl_compile_notice = False
        for remove, callback in ((callback_handler.remove_start_callback, start),
                                 (callback_handler.remove_end_callback, end)):
            with suppress(ValueError):  # torch._dynamo.reset() inside the block already cleared the callbacks
                remove(callback)


class EpisodeRecord:
    """Every finished training episode: return, success, how it ended, trip time; moving averages on demand."""

    def __init__(self, window: int = 201) -> None:
        self.window = window
        self.returns: list[torch.Tensor] = []
        self.success: list[torch.Tensor] = []
        self.failure: list[torch.Tensor] = []
        self.trip_time: list[torch.Tensor] = []
        self.count = 0

    def add(self, returns: torch.Tensor, success: torch.Tensor, failure: torch.Tensor, trip_time: torch.Tensor) -> int:
        """Append finished episodes (1-D tensors of equal length); returns how many were added."""
        k = int(returns.numel())
        if k:
            self.returns.append(returns.detach().reshape(-1).float().cpu())
            self.success.append(success.detach().reshape(-1).bool().cpu())
            self.failure.append(failure.detach().reshape(-1).long().cpu())
            self.trip_time.append(trip_time.detach().reshape(-1).float().cpu())
            self.count += k
        return k

    def column(self, name: str) -> torch.Tensor:
        """Every recorded episode's `name` (returns, success, failure or trip_time) as one tensor."""
        return self._cat(name)

    def _cat(self, name: str) -> torch.Tensor:
        parts = getattr(self, name)
        if len(parts) > 1:
            setattr(self, name, [torch.cat(parts)])
        return getattr(self, name)[0] if parts else torch.zeros(0)

    def moving_average(self, values: torch.Tensor) -> torch.Tensor:
        """Trailing mean over the last `window` episodes (fewer at the start), one value per episode."""
        c = torch.cat([torch.zeros(1, dtype=torch.float64), values.double().cumsum(0)])
        idx = torch.arange(1, values.numel() + 1)
        lo = (idx - self.window).clamp(min=0)
        return ((c[idx] - c[lo]) / (idx - lo)).float()

    def log(self, logger: ResumableTensorboardLogger, since: int) -> None:
        """Log episodes numbered `since` … count−1: each one's reward; then, at the last of them, the trailing
        `window`-episode averages of reward, success and each way of failing.

        Called after every batch (a few episodes): the averages are logged once a batch, not once an episode (a
        curve of the same values at every batch's end, a third of the events an episode costs), and only the last
        `window` episodes are read, so a batch costs the same at episode 20,000 as at episode 20."""
        if self.count <= since:
            return
        for i, r in enumerate(self._cat("returns")[since:].tolist(), start=since + 1):
            logger.log_scalar("episode/reward", r, step=i)
        tail = slice(-self.window, None)
        logger.log_scalar("episode/reward_avg201", float(self._cat("returns")[tail].double().mean()), step=self.count)
        logger.log_scalar("train/success_rate_avg201", float(self._cat("success")[tail].double().mean()),
                          step=self.count)
        failure = self._cat("failure")[tail]
        for code, name in FAILURE_NAMES.items():
            if name != "none":
                logger.log_scalar(f"train/outcome_{name}_avg201", float((failure == code).float().mean()),
                                  step=self.count)

    def recent_success_rate(self) -> float:
        s = self._cat("success")
        return float(s[-self.window :].float().mean()) if s.numel() else float("nan")

    def state_dict(self) -> dict:
        return {k: self._cat(k).clone() for k in ("returns", "success", "failure", "trip_time")} | {
            "window": self.window}

    def load_state_dict(self, state: dict) -> None:
        self.window = int(state["window"])
        for k in ("returns", "success", "failure", "trip_time"):
            setattr(self, k, [state[k].clone()] if state[k].numel() else [])
        self.count = int(state["returns"].numel())
