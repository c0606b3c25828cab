# The `mini` profile: a handful of sequences per dataset, for the CI regression check and quick
# end-to-end runs. Dotted keys override params.yaml (`make repro PROFILE=mini`).
simulate.europvi.n_train: 8
simulate.europvi.n_valtest: 6
simulate.nuscenes.n_train: 4
simulate.nuscenes.n_val: 2
split.europvi_require_all_val_ids: false
train.epochs: 2                # every run trains, on a tiny budget
train.windows_per_epoch: 32
train.val_max_windows: 16
train.val_n_samples: 5
