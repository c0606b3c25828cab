# All knobs of the pipeline, sectioned by stage.  This file is the `default` profile (the embedded
# simulator at the real datasets' sizes).  Other profiles are overrides in profiles/<name>.yaml,
# applied with `make repro PROFILE=mini` (see README).

# Which datasets run, and where their raw logs come from.
# source: `simulated` (the built-in simulator writes data/raw/<dataset>) or a path to a real copy
# (Euro-PVI: the folder with train.json/valtest.json; nuScenes: the dataroot holding v1.0-*/).
datasets:
  europvi:
    source: simulated       # simulated | real
    raw: data/raw/europvi   # folder ingest reads; for real data, the path of your copy
    timestamp_unit: auto    # unit of the integer timestamp strings: auto | s | ms | us | ns
    val_ids: data/europvi_val_ids.json   # official validation sequence ids of valtest.json
  nuscenes:
    source: simulated
    raw: data/raw/nuscenes  # the dataroot (holds v1.0-*/, samples/, maps/)
    version: v1.0-trainval  # v1.0-mini | v1.0-trainval

seed: 20210619

simulate:
  europvi:
    n_train: 792
    n_valtest: 285
    duration_s: [4.0, 11.0]      # uniform range of sequence lengths
    peds_per_seq: [2, 12]        # uniform integer range of pedestrians spawned
    bikes_per_seq: [0, 3]
    street_width_m: [6.0, 9.0]   # carriageway width (narrow European streets)
    sidewalk_width_m: [2.0, 4.0]
    ego_speed_mps: [4.0, 9.0]
    parked_car_prob: 0.5         # per 6 m of kerb
    obstacles_per_seq: [1, 4]
    crosswalks_per_seq: [0, 2]
    cross_prob: 0.55             # fraction of pedestrians whose intent is to cross
    ego_reaction_gain: 1.0       # strength of the pedestrians' reaction to the ego
    ego_yield: true              # ego brakes for pedestrians (time-to-collision rule)
    annotation_noise_m: 0.03
  nuscenes:
    n_train: 700
    n_val: 150
    duration_s: 20.0
    peds_per_seq: [3, 15]
    bikes_per_seq: [0, 1]
    vehicles_per_seq: [2, 8]
    static_objects_per_seq: [4, 20]   # barriers, cones (annotated like nuScenes)
    street_width_m: [14.0, 22.0]      # wide multi-lane roads
    sidewalk_width_m: [3.0, 6.0]
    ego_speed_mps: [6.0, 13.0]
    parked_car_prob: 0.3
    obstacles_per_seq: [1, 4]
    crosswalks_per_seq: [0, 1]
    cross_prob: 0.1
    ego_reaction_gain: 0.2
    ego_yield: true
    annotation_noise_m: 0.05

ingest:
  strict: false          # true: any quarantine row fails the stage

extract:
  europvi:
    obs_len: 5           # observed positions incl. t (0.5 s at 10 Hz)
    pred_len: 30         # 3 s at 10 Hz
    min_obs: 5
    stride: 5            # frames between consecutive windows of a sequence
  nuscenes:
    obs_len: 10          # up to 5 s at 2 Hz
    pred_len: 6          # 3 s at 2 Hz
    min_obs: 2           # at least 1 s observed (0.5 s of motion)
    stride: 1
  protocols: [leak_free, paper]

split:
  nuscenes_val_fraction: 0.15   # of the official train scenes, held out for model selection

stats:
  accel_smooth_s: 0.5           # centred moving average before differentiating (Fig. 3 right)
  distance_bins_m: [0, 5, 8, 12, 20, 30, 50]
  brake_decel_mps2: 1.0
  brake_radius_m: 10.0

protocol: leak_free             # leak_free | paper (DESIGN.md, "Evaluation protocol")

# Hyper-parameters per method. Runs refer to them by YAML alias, so a stage depends only on the
# method it trains (changing one method's param re-runs only its stages).
models:
  cv: &cv {}
  cv_sampled: &cv_sampled
    speed_sigma: 0.15          # relative speed noise (fraction of observed speed)
    heading_sigma_rad: 0.15    # heading noise (rad)
    min_speed_mps: 0.3         # below this speed the noise is absolute (m/s)

# The train/evaluate matrix: every run below is trained and evaluated on every dataset.
# Stage names are train@<dataset>-<run>; MLflow run names <dataset>/<run>.
runs:
  cv:         {method: cv, pp: false, pv: false, visual: none, model: *cv}
  cv_sampled: {method: cv_sampled, pp: false, pv: false, visual: none, model: *cv_sampled}

train:
  device: cpu                  # cpu | cuda

evaluate:
  n_samples: [20, 3]
  horizons_s: [1.0, 2.0, 3.0]
