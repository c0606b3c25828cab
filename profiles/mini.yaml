# The `mini` profile: a handful of sequences per dataset, for the CI regression check and quick
# end-to-end runs. Dotted keys override params.yaml (`make repro PROFILE=mini`).
simulate.europvi.n_train: 8
simulate.europvi.n_valtest: 6
simulate.nuscenes.n_train: 4
simulate.nuscenes.n_val: 2
split.europvi_require_all_val_ids: false
simulate.europvi.sensors.camera.width: 640      # mini: half-size images, sparse sweeps (tiny disk)
simulate.europvi.sensors.camera.height: 403
simulate.europvi.sensors.lidar.azimuth_step_deg: 2.0
simulate.nuscenes.sensors.scenes_per_split: 1
simulate.nuscenes.sensors.lidar.azimuth_step_deg: 2.0
# Transfer / joint experiments on the cheap sampled constant-velocity run only (the mini check
# exercises every code path of those stages; the learned runs are covered in-domain).
transfer.runs: [cv_sampled]
joint.runs: [cv_sampled]
train.max_steps: 4             # every run trains, on a tiny budget, validated every 2 steps ...
train.val_every_steps: 2
train.plateau_patience: 1      # ... and stops at the second validation unless it is > 1 % better (the plateau path)
train.batch_size: 8             # 4 steps x 8 windows x 2 seeds: the windows the mini run trained on before seeds
train.seeds: [0, 1]            # two seeds: the across-seeds path (mean, spread, intervals) in the same stages
train.parallel_seeds: 1        # one after the other in the stage's process (the test harness's fork server; the
train.threads: null            #   parallel-seeds path is tested in tests/unit/test_train.py), torch's default threads
train.val_max_windows: 16
train.precision: fp32          # the regression check compares float32 arithmetic: the same on CPUs with and without
                               #   native bfloat16 (train.precision auto would run bf16 on one and fp32 on the other)
train.lr_warmup_steps: 0       # the cosine schedule's code path at a constant lr: in 4 steps a decay (or the 50-step
train.lr_final_fraction: 1.0   #   warm-up: 2-8 % of lr) leaves too little training to tell cvae from beta_cvae
                               #   (tests/regression: their gap fell to 0.66 of the tolerance); the schedule: test_lr_schedule.py
train.val_n_samples: 5
evaluate.nll_n_samples: 50     # the KDE NLL pass on a subset of the test windows
evaluate.nll_max_windows: 8
dose.gains: [0.0, 1.0]         # the dose-response stages on the mini simulations (gain 0: the ego hidden from the agents)
dose.runs: [jbcvae_pp, jbcvae_pppv, cv_sampled]   # one method's pair and the sanity reference (Trajectron++'s code path: in-domain)
dose.effect.sequences: 4
