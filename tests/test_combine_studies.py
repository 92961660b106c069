"""`recipes/combine_studies.py`: several studies of one task in one table and figure."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from script_modules import load_script  # tests/ is on sys.path (pytest prepends it)


def _recipe():
    return load_script("recipes/combine_studies.py", "combine_studies_recipe")


def _study(folder: Path, task: str, swimmers: dict[str, float]) -> Path:
    folder.mkdir(parents=True)
    table = {n: {"runs": 5, "episodes": 12500, "success_mean": m, "success_std": 0.01} for n, m in swimmers.items()}
    (folder / "summary.json").write_text(json.dumps({"study": {"task": {"name": task}}, "swimmers": table}))
    return folder


def test_each_swimmer_comes_from_the_first_study_that_has_it_and_tasks_must_agree(tmp_path):
    recipe = _recipe()
    first = _study(tmp_path / "a", "published", {"naive": 0.004, "flow_blind": 0.2, "velocity": 0.997})
    second = _study(tmp_path / "b", "published", {"naive": 0.5, "track": 0.6})
    assert recipe.main([str(first), str(second), "--out", str(tmp_path / "out")]) == 0
    with open(tmp_path / "out" / "swimmers.csv", newline="") as fh:
        rows = {r["swimmer"]: r for r in csv.DictReader(fh)}
    assert list(rows) == ["naive", "flow_blind", "velocity", "track"]
    assert rows["naive"]["success_mean_percent"] == "0.40" and rows["naive"]["study"] == first.as_posix()
    assert rows["track"]["study"] == second.as_posix() and rows["track"]["published_mean_percent"] == ""
    assert rows["flow_blind"]["published_mean_percent"] == "39.4" and rows["flow_blind"]["letter_percent"] == "40.0"
    assert rows["flow_blind"]["difference_in_published_std"] == f"{(20.0 - 39.4) / 5.8:.2f}"  # the study's own table
    assert (tmp_path / "out" / "success_rates.png").stat().st_size > 10_000
    letter = _study(tmp_path / "c", "letter", {"track": 0.1})
    with pytest.raises(SystemExit, match="letter task"):
        recipe.main([str(first), str(letter), "--out", str(tmp_path / "out2")])


def test_a_swimmer_without_a_label_is_named_by_its_sensor_set():
    from navrl.studies.published_results import swimmer_label

    assert swimmer_label("flow_blind") == "flow-blind" and swimmer_label("velocity_gradient") == "velocity-gradient"
