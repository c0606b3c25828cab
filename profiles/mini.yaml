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
# Transfer / joint experiments on the runs this branch has (the models branch adds tpp_*/jbcvae_*;
# after it lands these may name them: their mini training is then part of the regression check).
transfer.runs: [cv_sampled]
joint.runs: [cv_sampled]
