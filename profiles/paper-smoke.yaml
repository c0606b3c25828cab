# The CI smoke run of the `paper` profile (tests/regression/test_paper_profile.py): applied on top of
# `mini` + `paper`, it caps only what a CPU cannot afford in CI -- the device, the step budget and the
# NLL pass -- and keeps everything else of `paper` (seeds, plateau rule, whole validation split,
# bootstrap).  Not a profile to use for results.
train.device: cpu
evaluate.device: cpu
train.max_steps: 4
train.val_every_steps: 2
runs.sgan_pp.train.max_steps: 4
runs.sgan_pppv.train.max_steps: 4
scene_runs.sophie_pp.train.max_steps: 4
scene_runs.sophie_pppv.train.max_steps: 4
runs.tpp_pp.train.max_steps: 4
runs.tpp_pppv.train.max_steps: 4
evaluate.nll_n_samples: 50
evaluate.nll_max_windows: 4
