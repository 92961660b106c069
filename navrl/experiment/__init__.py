"""The run core on top of the learners: what a run is (`config`), the learner protocol (`learner`), what a run is
built from (`factories`), its life on disk (`run`), the one training loop (`training`; V-RACER's entry point
`single_run`), K V-RACER runs stacked (`stacked_runs`) and many stacks on a few cores (`schedule`), then
`evaluation`, `export`, one run's `figures`, `monitor` and `checkpoint`.  The studies are `navrl.studies`."""
