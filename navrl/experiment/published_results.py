"""What the reproduction study is judged against: the letter's and the published version's success rates.

One home for these numbers because the study's tables (`navrl.experiment.study`) and its figures
(`navrl.experiment.figures`) both print them beside ours; a leaf module, so the figures (imported by every training
run) need not import the study's orchestration.
"""

from __future__ import annotations

__all__ = ["LABELS", "LETTER", "PUBLISHED", "SWIMMERS"]

#: the swimmers (sensor sets) the letter trains, in its order
SWIMMERS = ("flow_blind", "vorticity", "velocity")
#: the letter's success rates (percent) and how it states them
LETTER = {"naive": (1.2, "1.2 %"), "flow_blind": (40.0, "nearly 40 %"), "vorticity": (47.2, "47.2 %"),
          "velocity": (100.0, "near 100 %")}
#: the published version's success rates (percent): mean and one std over its 5 trainings, 12,500 test episodes
PUBLISHED = {"naive": (1.3, 0.4), "flow_blind": (39.4, 5.8), "vorticity": (47.2, 8.7), "velocity": (99.9, 0.1)}
#: how tables and figures name each policy
LABELS = {"naive": "naive", "flow_blind": "flow-blind", "vorticity": "vorticity", "velocity": "velocity"}
