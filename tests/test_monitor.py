"""TensorBoard logging read back from real event files, including a resumed run's purge of orphaned steps."""

from __future__ import annotations

import io
import time
import types

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tqdm import tqdm

from navrl.experiment.monitor import COMPILE_NOTICE, EpisodeRecord, ResumableTensorboardLogger, compile_notice

try:  # torch's compile callbacks carry the notice; without them it shows nothing and these tests skip
    from torch._dynamo.callback import callback_handler
except ImportError:
    callback_handler = None
needs_callbacks = pytest.mark.skipif(callback_handler is None, reason="this torch has no dynamo compile callbacks")


def _scalars(logdir, tag):
    acc = EventAccumulator(str(logdir), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    return [(e.step, e.value) for e in acc.Scalars(tag)] if tag in acc.Tags()["scalars"] else []


def test_episode_record_moving_average_and_state():
    rec = EpisodeRecord(window=3)
    rec.add(torch.tensor([1.0, 2.0]), torch.tensor([True, False]), torch.tensor([0, 1]), torch.tensor([3.0, 4.0]))
    rec.add(torch.tensor([3.0, 4.0]), torch.tensor([True, True]), torch.tensor([0, 0]), torch.tensor([5.0, 6.0]))
    avg = rec.moving_average(rec._cat("returns"))
    torch.testing.assert_close(avg, torch.tensor([1.0, 1.5, 2.0, 3.0]))
    assert abs(rec.recent_success_rate() - 2 / 3) < 1e-6
    other = EpisodeRecord()
    other.load_state_dict(rec.state_dict())
    assert other.count == 4 and other.window == 3


def test_scalars_and_figures_reach_event_files(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    logger = ResumableTensorboardLogger("run", log_dir=str(tmp_path))
    rec = EpisodeRecord(window=201)
    rec.add(torch.arange(5.0), torch.ones(5, dtype=torch.bool), torch.zeros(5, dtype=torch.long), torch.ones(5))
    rec.log(logger, since=0)
    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    logger.log_figure("eval/trajectories", fig, step=5)
    logger.experiment.flush()
    assert [s for s, _ in _scalars(tmp_path / "run", "episode/reward")] == [1, 2, 3, 4, 5]
    acc = EventAccumulator(str(tmp_path / "run"), size_guidance={"images": 0})
    acc.Reload()
    assert "eval/trajectories" in acc.Tags()["images"]


class _Scalars:
    """A logger that keeps what it is given: {tag: [(step, value), ...]}."""

    def __init__(self):
        self.logged: dict[str, list[tuple[int, float]]] = {}

    def log_scalar(self, tag, value, step):
        self.logged.setdefault(tag, []).append((step, value))


def test_logging_batch_by_batch_gives_every_reward_and_each_batch_end_the_trailing_means():
    """`EpisodeRecord.log` logs every new episode's reward, and at each batch's last episode the trailing means of
    the whole record (`moving_average`) there: for windows reaching back past many earlier batches, and for the
    first episodes (fewer than a window)."""
    gen = torch.Generator().manual_seed(0)
    rec, logger, since, ends = EpisodeRecord(window=7), _Scalars(), 0, []
    for size in (0, 1, 3, 2, 9, 1, 0, 4, 20, 1):
        rec.add(torch.randn(size, generator=gen), torch.rand(size, generator=gen) < 0.4,
                torch.randint(0, 3, (size,), generator=gen), torch.rand(size, generator=gen))
        rec.log(logger, since=since)
        since = rec.count
        ends += [rec.count] if size else []
    returns, success = rec._cat("returns"), rec._cat("success").float()
    assert [s for s, _ in logger.logged["episode/reward"]] == list(range(1, rec.count + 1))
    torch.testing.assert_close(torch.tensor([v for _, v in logger.logged["episode/reward"]]), returns)
    at_ends = torch.tensor(ends) - 1
    for tag, expected in (("episode/reward_avg201", rec.moving_average(returns)[at_ends]),
                          ("train/success_rate_avg201", rec.moving_average(success)[at_ends])):
        assert [s for s, _ in logger.logged[tag]] == ends, tag
        torch.testing.assert_close(torch.tensor([v for _, v in logger.logged[tag]]), expected, atol=1e-6, rtol=0)
    exits = torch.tensor([float((rec._cat("failure")[max(0, e - 7):e] == 1).float().mean()) for e in ends])
    torch.testing.assert_close(torch.tensor([v for _, v in logger.logged["train/outcome_exit_avg201"]]), exits)


def test_a_logged_figure_is_the_image_savefig_draws():
    """`log_figure` draws with Agg at 90 dpi instead of a PNG round trip: the same pixels as ``savefig(dpi=90)``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from PIL import Image

    def figure():
        fig, ax = plt.subplots(figsize=(4, 3))
        ax.plot([0, 1, 2], [0, 1, 0], "r-")
        ax.set_title("a figure")
        return fig

    buf = io.BytesIO()
    fig = figure()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    buf.seek(0)
    saved = np.asarray(Image.open(buf).convert("RGB")).astype(float)
    seen = {}
    logger = types.SimpleNamespace(experiment=types.SimpleNamespace(
        add_image=lambda tag, image, global_step, dataformats: seen.update(image=image, format=dataformats)))
    ResumableTensorboardLogger.log_figure(logger, "t", figure(), step=0)
    assert seen["format"] == "HWC" and seen["image"].shape == saved.shape == (270, 360, 3)
    assert np.abs(seen["image"].astype(float) - saved).mean() < 0.5


def test_resumed_run_drops_steps_logged_after_the_checkpoint(tmp_path):
    first = ResumableTensorboardLogger("run", log_dir=str(tmp_path))
    for step in range(1, 11):
        first.log_scalar("x", float(step), step=step)
    first.experiment.flush()
    first.experiment.close()
    # TensorBoard reads a folder's event files in name order, events.out.tfevents.<second>.<host>.<pid>.<n>: two
    # writers of one process in one second can sort ".10" before ".9" (seen under pytest-xdist, whose workers have
    # written many). A resumed run is a later process; here the second writer starts in a later second.
    start = int(time.time())
    while int(time.time()) == start:
        time.sleep(0.05)
    # killed after step 10, last checkpoint at step 6: the resumed run logs 7.. again
    second = ResumableTensorboardLogger("run", log_dir=str(tmp_path), purge_step=7)
    for step in range(7, 13):
        second.log_scalar("x", 100.0 + step, step=step)
    second.experiment.flush()
    steps = _scalars(tmp_path / "run", "x")
    assert [s for s, _ in steps] == list(range(1, 13))  # no gap, no duplicate
    assert dict(steps)[8] == 108.0  # the resumed values win


def _fresh_compiled(fn):
    """``fn`` compiled anew: dynamo caches by code object, so a copy of the code compiles again on every call."""
    return torch.compile(types.FunctionType(fn.__code__.replace(), fn.__globals__, fn.__name__), backend="eager")


def _double_plus_one(x):
    return 2 * x + 1


def _callbacks():
    return list(callback_handler.start_callbacks), list(callback_handler.end_callbacks)


@needs_callbacks
def test_the_progress_bar_says_it_is_compiling_while_torch_compile_works_then_shows_its_values_again():
    out = io.StringIO()
    bar = tqdm(total=10, file=out, mininterval=0)
    bar.set_postfix(success="1.0%")
    during = []

    def spy(_args=None):  # registered after the notice's own callback, so it runs after it
        during.append(bar.postfix)

    before = _callbacks()
    with compile_notice(bar):
        callback_handler.register_start_callback(spy)
        try:
            assert torch.equal(_fresh_compiled(_double_plus_one)(torch.ones(3)), torch.full((3,), 3.0))
        finally:
            callback_handler.remove_start_callback(spy)
        assert bar.postfix == "success=1.0%"  # back once the compile ended
        with compile_notice(bar):  # a second notice on the same bar adds nothing
            assert len(callback_handler.start_callbacks) == len(before[0]) + 1
    assert during == [COMPILE_NOTICE]
    assert COMPILE_NOTICE in out.getvalue()
    assert _callbacks() == before  # nothing left registered
    bar.close()


@needs_callbacks
def test_the_compile_notice_goes_when_the_block_raises_or_a_compile_fails():
    bar = tqdm(total=10, file=io.StringIO(), mininterval=0)
    bar.set_postfix(success="1.0%")
    before = _callbacks()

    def broken(x):
        return x + undefined_name  # noqa: F821  (a NameError while dynamo traces)

    try:
        with compile_notice(bar):
            try:
                _fresh_compiled(broken)(torch.ones(3))
            except NameError:
                pass
            assert bar.postfix == "success=1.0%"  # the failed compile took its notice back
            raise KeyError("the loop stopped")
    except KeyError:
        pass
    assert _callbacks() == before
    with compile_notice(bar):  # and the bar takes a notice again
        assert len(callback_handler.start_callbacks) == len(before[0]) + 1
    bar.close()


@needs_callbacks
def test_a_disabled_progress_bar_gets_no_compile_notice():
    bar = tqdm(total=10, disable=True)
    before = _callbacks()
    with compile_notice(bar):
        assert _callbacks() == before


def test_scalars_are_read_back_once_per_step_the_resumed_value_winning(tmp_path):
    """`read_scalars` (figures, `recipes/plot_runs.py`) and `tensorboard_series` (`ablations.py status`) read the
    event files through one definition: a step logged again after a resume is read once, with its later value."""
    from torch.utils.tensorboard import SummaryWriter

    from navrl.experiment.export import tensorboard_series
    from navrl.studies.figures import read_scalars

    with SummaryWriter(str(tmp_path / "run")) as tb:
        for step, value in ((1, 0.1), (2, 0.2), (2, 0.25), (3, 0.3)):  # step 2 twice: logged, then again on resume
            tb.add_scalar("eval/success_rate", value, step)
        tb.add_scalar("eval/outcome_timeout", 0.5, 3)
    steps, values = read_scalars(str(tmp_path / "run"), "eval/success_rate")
    assert steps.tolist() == [1, 2, 3] and values == pytest.approx([0.1, 0.25, 0.3])
    series = tensorboard_series(tmp_path / "run", ("eval/success_rate", "eval/outcome_timeout", "eval/none"))
    assert series["eval/outcome_timeout"] == [(3, pytest.approx(0.5))] and series["eval/none"] == []
    assert tensorboard_series(tmp_path / "absent", ("eval/success_rate",)) == {"eval/success_rate": []}
    with pytest.raises(KeyError, match="'eval/none'; its scalars are: eval/outcome_timeout, eval/success_rate"):
        read_scalars(str(tmp_path / "run"), "eval/none")
    with pytest.raises(KeyError, match="holds no TensorBoard event files"):
        read_scalars(str(tmp_path / "absent"), "eval/success_rate")
