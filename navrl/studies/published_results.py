"""What the reproduction study is judged against: the letter's and the published version's success rates.

One home for these numbers because the study's tables (`navrl.studies.study`) and its figures
(`navrl.studies.figures`) both print them beside ours; a leaf module, so the figures need not import the study's
orchestration.  No training run imports it.
"""

from __future__ import annotations

__all__ = ["DOUBLE_GYRE_PUBLISHED", "DOUBLE_GYRE_TRANSFER", "LABELS", "LETTER", "PUBLISHED", "SWIMMERS",
           "letter_for", "published_for", "swimmer_label"]

#: the swimmers (sensor sets) the letter trains, in its order
SWIMMERS = ("flow_blind", "vorticity", "velocity")
#: the letter's success rates (percent) and how it states them
LETTER = {"naive": (1.2, "1.2 %"), "flow_blind": (40.0, "nearly 40 %"), "vorticity": (47.2, "47.2 %"),
          "velocity": (100.0, "near 100 %")}
#: the published version's success rates (percent): mean and one std over its 5 trainings, 12,500 test episodes
PUBLISHED = {"naive": (1.3, 0.4), "flow_blind": (39.4, 5.8), "vorticity": (47.2, 8.7), "velocity": (99.9, 0.1)}
#: how tables and figures name each policy
LABELS = {"naive": "naive", "flow_blind": "flow-blind", "vorticity": "vorticity", "velocity": "velocity",
          "track_vorticity": "track+vort."}


def swimmer_label(name: str) -> str:
    """How tables and figures name a swimmer: `LABELS`, else its sensor set's name with hyphens (any registered
    set can be trained, e.g. ``track``)."""
    return LABELS.get(name, name.replace("_", "-"))


#: the published version's double-gyre results (percent, mean ± std over its trainings): the naive heading and a
#: velocity swimmer trained on the gyre
DOUBLE_GYRE_PUBLISHED = {"naive": (40.9, 1.1), "velocity": (87.4, 3.1)}
#: the published version's velocity swimmer trained on the cylinder wake and applied to the gyre unchanged
DOUBLE_GYRE_TRANSFER = (4.1, 2.0)


def published_for(task: str) -> dict[str, tuple[float, float]]:
    """The published (mean, std) success rates of a task's policies (the cylinder's for any cylinder task)."""
    return DOUBLE_GYRE_PUBLISHED if task == "double_gyre" else PUBLISHED


def letter_for(task: str) -> dict[str, tuple[float, str]]:
    """The letter's success rates of a task's policies (the letter has no double gyre: empty)."""
    return {} if task == "double_gyre" else LETTER
