# The `paper` profile: the papers' training budgets and evaluation protocol, meant for a GPU
# (docs/results.md "The paper profile").  Dotted keys override params.yaml (`make repro PROFILE=paper`).
# Model sizes are already the papers' in params.yaml (models:); the data stages are unchanged.
# Budgets: the released code's epochs, in optimiser steps of 64 windows on the default nuScenes train
# split (~310 steps an epoch; the Euro-PVI one is ~3x smaller, so there the cap is ~3x more epochs);
# the plateau rule (patience 10 validations of 500 steps, 0.5 %) usually stops earlier.
train.device: cuda
evaluate.device: cuda
train.max_steps: 62000                 # Joint-beta-cVAE release: 200 epochs of batch 64 (cVAE / beta-cVAE too)
train.val_every_steps: 500
train.plateau_patience: 10
train.plateau_min_rel_improvement: 0.005
train.seeds: [0, 1, 2, 3, 4]
train.parallel_seeds: 1                # one GPU: the seeds one after the other, each with the whole device ...
train.threads: null                    # ... and torch's default CPU threads
train.val_max_windows: null            # model selection on the whole validation split
train.lr_schedule: release             # each release's own lr schedule (the cVAE family's and Trajectron++'s 0.9999 per step)
runs.sgan_pp.train.max_steps: 20000    # Social-GAN release (scripts/run_traj.sh): --num_iterations 20000
runs.sgan_pppv.train.max_steps: 20000
scene_runs.sophie_pp.train.max_steps: 20000  # SoPhie: no released code; Social-GAN's budget
scene_runs.sophie_pppv.train.max_steps: 20000
runs.tpp_pp.train.max_steps: 6200      # Trajectron++ release (nuScenes README): --train_epochs 20
runs.tpp_pppv.train.max_steps: 6200
evaluate.nll_max_windows: null         # KDE NLL from 2000 samples on EVERY test target (the published protocol)
