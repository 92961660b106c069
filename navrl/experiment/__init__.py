"""Navigation experiments on top of `navrl.vracer`: what a run is (`config`), what it is built from (`factories`),
its life on disk (`run`), training one run (`single_run`) or K runs stacked (`stacked_runs`) and many stacks on a
few cores (`schedule`), then `evaluation`, `export`, `figures`, `monitor` and the reproduction study (`study`, with
`wake_analysis` and the numbers it is judged against, `published_results`)."""
