# The `mini` profile: a handful of sequences per dataset, for the CI regression check and quick
# end-to-end runs. Dotted keys override params.yaml (`make repro PROFILE=mini`).
simulate.europvi.n_train: 8
simulate.europvi.n_valtest: 6
simulate.nuscenes.n_train: 4
simulate.nuscenes.n_val: 2
split.europvi_require_all_val_ids: false
# Transfer / joint experiments on the runs this branch has (the models branch adds tpp_*/jbcvae_*;
# after it lands these may name them: their mini training is then part of the regression check).
transfer.runs: [cv_sampled]
joint.runs: [cv_sampled]
