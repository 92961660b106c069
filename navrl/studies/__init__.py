"""The studies built on trained runs, apart from the run core (`navrl.experiment`): the reproduction study
(`study`, with `wake_analysis` and the numbers it is judged against, `published_results`), its `ablations`, the
sensor-noise sweep (`noise`), the family of wakes (`reynolds`), the naive swimmer's task sensitivity
(`sensitivity`), sweeps on Ray (`ray_sweep`) and every study figure (`figures`).  A training run imports none of
them."""
