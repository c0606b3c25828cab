# The pipeline: raw logs -> normalised tables -> windows + splits -> models -> metrics -> report.
# One stage = one script in pipeline/ (itself a dep); every path is named once, here, and passed on
# the command line (paths a user sets, datasets.<ds>.raw, in double quotes: they may hold spaces).
# `dvc dag` draws it.
stages:
  simulate:
    matrix:
      dataset: ${datasets}
    cmd: python pipeline/simulate.py --dataset ${item.dataset} --out data/raw/${item.dataset}
    deps:
      - pipeline/simulate.py
      - src/pvi/sim
      - src/pvi/sensors/geometry.py            # quat_to_matrix (the simulated rig)
      - src/pvi/data/splits.py                 # load_val_ids
      - src/pvi/formats/nuscenes_splits.json   # official scene names of the nuScenes profile
      - src/pvi/formats/nuscenes.py            # official_scene_lists
      - data/europvi_val_ids.json              # valtest.json must hold the official val ids
    params:
      - seed
      - datasets.${item.dataset}.source
      - datasets.europvi.val_ids
      - simulate.${item.dataset}
    outs:
      - data/raw/${item.dataset}

  ingest:
    foreach: ${datasets}
    do:
      cmd: >-
        python pipeline/ingest.py --dataset ${key} --raw "${item.raw}" --out data/interim/${key}
      deps:
        - pipeline/ingest.py
        - src/pvi/formats
        - src/pvi/data/schema.py
        - ${item.raw}
      params:
        - datasets.${key}
        - ingest
      outs:
        - data/interim/${key}

  extract:
    matrix:
      dataset: ${datasets}
    cmd: >-
      python pipeline/extract.py --dataset ${item.dataset}
      --interim data/interim/${item.dataset} --out data/processed/${item.dataset}/windows
    deps:
      - pipeline/extract.py
      - src/pvi/data/extract.py
      - src/pvi/data/tracks.py
      - src/pvi/data/interaction.py
      - src/pvi/data/schema.py
      - src/pvi/data/windows.py
      - data/interim/${item.dataset}
    params:
      - extract.${item.dataset}
      - extract.protocols
      - extract.keep_classes
      - extract.dt_rel_tolerance
      - extract.clock_tolerance_steps
      - extract.position_resolution_m
      - extract.max_sequence_frames
      - extract.max_sequence_mib
      - extract.plausible_step_s
    outs:
      - data/processed/${item.dataset}/windows

  split:
    matrix:
      dataset: ${datasets}
    cmd: >-
      python pipeline/split.py --dataset ${item.dataset}
      --interim data/interim/${item.dataset} --out data/processed/${item.dataset}/splits.parquet
    deps:
      - pipeline/split.py
      - src/pvi/data/splits.py
      - data/interim/${item.dataset}
      - data/europvi_val_ids.json
    params:
      - seed
      - split
      - datasets.europvi.val_ids
    outs:
      - data/processed/${item.dataset}/splits.parquet

  render:
    foreach: ${datasets}
    do:
      cmd: >-
        python pipeline/render.py --dataset ${key} --windows data/processed/${key}/windows
        --interim data/interim/${key} --raw "${item.raw}" --out data/features/${key}
      deps:
        - pipeline/render.py
        - src/pvi/sensors
        - src/pvi/data/schema.py
        - data/processed/${key}/windows
        - data/interim/${key}
        - ${item.raw}                            # the sensor files (paths of the sensors table)
      params:
        - seed
        - render.workers
        - render.crop_px
        - render.out_px
        - render.bev_size_m
        - render.bev_res_m
        - render.bev_max_height_m
        - render.bev_north
        - render.sensors.${key}
        - render.ground
        - render.scene
        - render.frame_check
        - render.max_sensor_file_mb
        - datasets.${key}                        # version: the nuScenes tables holding map.json / log.json; sensors_dir: the Euro-PVI map.png
      outs:
        - data/features/${key}

  sensor_samples:                              # contact sheet (same script, --sheet)
    cmd: >-
      python pipeline/render.py --sheet --dataset europvi --windows data/processed/europvi/windows
      --interim data/interim/europvi --raw "${datasets.europvi.raw}" --features data/features/europvi
      --splits data/processed/europvi/splits.parquet --out reports/figures/sensor_samples.png
    deps:
      - pipeline/render.py
      - src/pvi/sensors
      - src/pvi/formats                        # reads the real keyframe (render.contact_sheet)
      - data/features/europvi
      - data/processed/europvi/windows
      - data/processed/europvi/splits.parquet
      - data/interim/europvi
      - ${datasets.europvi.raw}
    params:
      - seed
      - render
      - datasets.nuscenes
      - ingest
    outs:
      - reports/figures/sensor_samples.png:
          cache: false

  stats:
    cmd: >-
      python pipeline/stats.py --interim data/interim --processed data/processed
      --out reports/dataset_stats.json --figures reports/figures/stats
    deps:
      - pipeline/stats.py
      - src/pvi/data
      - data/interim/europvi
      - data/interim/nuscenes
      - data/processed/europvi
      - data/processed/nuscenes
    params:
      - stats
      - datasets
      - extract.plausible_step_s
      - extract.max_sequence_frames
    metrics:
      - reports/dataset_stats.json:
          cache: false
    outs:
      - reports/figures/stats:
          cache: false

  train:
    matrix:
      dataset: ${datasets}
      run: ${runs}
    cmd: >-
      python pipeline/train.py --dataset ${item.dataset} --run ${item.run}
      --windows data/processed/${item.dataset}/windows
      --splits data/processed/${item.dataset}/splits.parquet
      --out models/${item.dataset}/${item.run} --checkpoints checkpoints/${item.dataset}/${item.run}
    deps:
      - pipeline/train.py
      - src/pvi/models
      - src/pvi/train
      - src/pvi/metrics
      - data/processed/${item.dataset}/windows
      - data/processed/${item.dataset}/splits.parquet
    params:
      - protocol
      - train
      - runs.${item.run}
    outs:
      - models/${item.dataset}/${item.run}

  evaluate:
    matrix:
      dataset: ${datasets}
      run: ${runs}
    cmd: >-
      python pipeline/evaluate.py --dataset ${item.dataset} --run ${item.run}
      --model models/${item.dataset}/${item.run}
      --windows data/processed/${item.dataset}/windows
      --splits data/processed/${item.dataset}/splits.parquet
      --out reports/metrics/${item.dataset}/${item.run}.json
    deps:
      - pipeline/evaluate.py
      - src/pvi/metrics
      - src/pvi/models
      - src/pvi/train
      - models/${item.dataset}/${item.run}
      - data/processed/${item.dataset}/windows
      - data/processed/${item.dataset}/splits.parquet
    params:
      - seed
      - protocol
      - evaluate
      - runs.${item.run}
    metrics:
      - reports/metrics/${item.dataset}/${item.run}.json:
          cache: false
    outs:
      - reports/metrics/${item.dataset}/${item.run}.targets.parquet   # per-target errors of every seed (the report's intervals)


  # The paper protocol beside the default (params paper_protocol): the same scripts with --protocol paper, the
  # models and metrics in their own folders (the report finds the MLflow runs by their tag protocol=paper).
  train_paper:
    matrix:
      dataset: ${datasets}
      run: ${paper_protocol.runs}
    cmd: >-
      python pipeline/train.py --dataset ${item.dataset} --run ${item.run} --protocol paper
      --windows data/processed/${item.dataset}/windows
      --splits data/processed/${item.dataset}/splits.parquet
      --out models/paper_protocol/${item.dataset}/${item.run}
      --checkpoints checkpoints/paper_protocol/${item.dataset}/${item.run}
    deps:
      - pipeline/train.py
      - src/pvi/models
      - src/pvi/train
      - src/pvi/metrics
      - data/processed/${item.dataset}/windows
      - data/processed/${item.dataset}/splits.parquet
    params:
      - train
      - runs.${item.run}
    outs:
      - models/paper_protocol/${item.dataset}/${item.run}

  evaluate_paper:
    matrix:
      dataset: ${datasets}
      run: ${paper_protocol.runs}
    cmd: >-
      python pipeline/evaluate.py --dataset ${item.dataset} --run ${item.run} --protocol paper
      --model models/paper_protocol/${item.dataset}/${item.run}
      --windows data/processed/${item.dataset}/windows
      --splits data/processed/${item.dataset}/splits.parquet
      --out reports/metrics/paper_protocol/${item.dataset}/${item.run}.json
    deps:
      - pipeline/evaluate.py
      - src/pvi/metrics
      - src/pvi/models
      - src/pvi/train
      - models/paper_protocol/${item.dataset}/${item.run}
      - data/processed/${item.dataset}/windows
      - data/processed/${item.dataset}/splits.parquet
    params:
      - seed
      - evaluate
      - runs.${item.run}
    metrics:
      - reports/metrics/paper_protocol/${item.dataset}/${item.run}.json:
          cache: false
    outs:
      - reports/metrics/paper_protocol/${item.dataset}/${item.run}.targets.parquet

  # SoPhie (params scene_runs: social + physical attention over the render stage's scene raster) on
  # every dataset: the same scripts with --features, the render stage's output.
  train_scene:
    matrix:
      dataset: ${datasets}
      run: ${scene_runs}
    cmd: >-
      python pipeline/train.py --dataset ${item.dataset} --run ${item.run}
      --windows data/processed/${item.dataset}/windows
      --splits data/processed/${item.dataset}/splits.parquet
      --features data/features/${item.dataset}
      --out models/${item.dataset}/${item.run} --checkpoints checkpoints/${item.dataset}/${item.run}
    deps:
      - pipeline/train.py
      - src/pvi/models
      - src/pvi/train
      - src/pvi/metrics
      - src/pvi/data/features.py
      - data/processed/${item.dataset}/windows
      - data/processed/${item.dataset}/splits.parquet
      - data/features/${item.dataset}
    params:
      - protocol
      - train
      - scene_runs.${item.run}
    outs:
      - models/${item.dataset}/${item.run}

  evaluate_scene:
    matrix:
      dataset: ${datasets}
      run: ${scene_runs}
    cmd: >-
      python pipeline/evaluate.py --dataset ${item.dataset} --run ${item.run}
      --model models/${item.dataset}/${item.run}
      --windows data/processed/${item.dataset}/windows
      --splits data/processed/${item.dataset}/splits.parquet
      --features data/features/${item.dataset}
      --out reports/metrics/${item.dataset}/${item.run}.json
    deps:
      - pipeline/evaluate.py
      - src/pvi/metrics
      - src/pvi/models
      - src/pvi/train
      - src/pvi/data/features.py
      - models/${item.dataset}/${item.run}
      - data/processed/${item.dataset}/windows
      - data/processed/${item.dataset}/splits.parquet
      - data/features/${item.dataset}
    params:
      - seed
      - protocol
      - evaluate
      - scene_runs.${item.run}
    metrics:
      - reports/metrics/${item.dataset}/${item.run}.json:
          cache: false
    outs:
      - reports/metrics/${item.dataset}/${item.run}.targets.parquet   # per-target errors of every seed (the report's intervals)

  # Runs with camera / lidar input (params visual_runs) on visual_datasets only: the same scripts
  # with --features, the render stage's output.  visual_datasets is [] until the render stage
  # exists (no stage is generated then); see README "Training budget".
  train_visual:
    matrix:
      dataset: ${visual_datasets}
      run: ${visual_runs}
    cmd: >-
      python pipeline/train.py --dataset ${item.dataset} --run ${item.run}
      --windows data/processed/${item.dataset}/windows
      --splits data/processed/${item.dataset}/splits.parquet
      --features data/features/${item.dataset}
      --out models/${item.dataset}/${item.run} --checkpoints checkpoints/${item.dataset}/${item.run}
    deps:
      - pipeline/train.py
      - src/pvi/models
      - src/pvi/train
      - src/pvi/metrics
      - src/pvi/data/features.py
      - data/processed/${item.dataset}/windows
      - data/processed/${item.dataset}/splits.parquet
      - data/features/${item.dataset}
    params:
      - protocol
      - train
      - visual_runs.${item.run}
    outs:
      - models/${item.dataset}/${item.run}

  evaluate_visual:
    matrix:
      dataset: ${visual_datasets}
      run: ${visual_runs}
    cmd: >-
      python pipeline/evaluate.py --dataset ${item.dataset} --run ${item.run}
      --model models/${item.dataset}/${item.run}
      --windows data/processed/${item.dataset}/windows
      --splits data/processed/${item.dataset}/splits.parquet
      --features data/features/${item.dataset}
      --out reports/metrics/${item.dataset}/${item.run}.json
    deps:
      - pipeline/evaluate.py
      - src/pvi/metrics
      - src/pvi/models
      - src/pvi/train
      - src/pvi/data/features.py
      - models/${item.dataset}/${item.run}
      - data/processed/${item.dataset}/windows
      - data/processed/${item.dataset}/splits.parquet
      - data/features/${item.dataset}
    params:
      - seed
      - protocol
      - evaluate
      - visual_runs.${item.run}
    metrics:
      - reports/metrics/${item.dataset}/${item.run}.json:
          cache: false
    outs:
      - reports/metrics/${item.dataset}/${item.run}.targets.parquet   # per-target errors of every seed (the report's intervals)

  # ---- experiments (issue 5, section 2; README "Experiments") ----
  resample:            # Euro-PVI at the nuScenes frame rate (2 Hz)
    cmd: python pipeline/resample.py --interim data/interim/europvi --out data/interim/europvi_2hz
    deps:
      - pipeline/resample.py
      - src/pvi/experiments/resample.py
      - src/pvi/data/tracks.py
      - data/interim/europvi
    params:
      - transfer.resample
    outs:
      - data/interim/europvi_2hz

  extract_experiment:  # windows with the experiments' settings (pipeline/extract.py --params-section)
    foreach:
      europvi_2hz:         {dataset: europvi, interim: data/interim/europvi_2hz, section: transfer.extract}
      transfer-nuscenes:   {dataset: nuscenes, interim: data/interim/nuscenes, section: transfer.extract}
      joint-europvi_2hz:   {dataset: europvi, interim: data/interim/europvi_2hz, section: joint.extract}
      joint-nuscenes:      {dataset: nuscenes, interim: data/interim/nuscenes, section: joint.extract}
    do:
      cmd: >-
        python pipeline/extract.py --dataset ${item.dataset} --interim ${item.interim}
        --params-section ${item.section} --out data/processed/experiments/${key}/windows
      deps:
        - pipeline/extract.py
        - src/pvi/data/extract.py
        - src/pvi/data/tracks.py
        - src/pvi/data/interaction.py
        - src/pvi/data/schema.py
        - src/pvi/data/windows.py
        - ${item.interim}
      params:
        - ${item.section}
        - extract.protocols
        - extract.keep_classes
        - extract.dt_rel_tolerance
        - extract.clock_tolerance_steps
        - extract.position_resolution_m
        - extract.max_sequence_frames
        - extract.max_sequence_mib
        - extract.plausible_step_s
      outs:
        - data/processed/experiments/${key}/windows

  combine:             # joint training sets (sequence ids prefixed with the part's name)
    foreach:
      nuscenes: >-
        --part nuscenes data/processed/experiments/joint-nuscenes/windows data/processed/nuscenes/splits.parquet
      nuscenes+europvi: >-
        --part nuscenes data/processed/experiments/joint-nuscenes/windows data/processed/nuscenes/splits.parquet
        --part europvi_2hz data/processed/experiments/joint-europvi_2hz/windows data/processed/europvi/splits.parquet
    do:
      cmd: python pipeline/combine.py ${item} --out data/processed/experiments/train-${key}
      deps:
        - pipeline/combine.py
        - src/pvi/experiments/combine.py
        - data/processed/experiments/joint-nuscenes/windows
        - data/processed/experiments/joint-europvi_2hz/windows
        - data/processed/nuscenes/splits.parquet
        - data/processed/europvi/splits.parquet
      outs:
        - data/processed/experiments/train-${key}

  train_joint:
    matrix:
      train_set: [nuscenes, nuscenes+europvi]
      run: ${joint.runs}
    cmd: >-
      python pipeline/train.py --dataset ${item.train_set} --run ${item.run}
      --windows data/processed/experiments/train-${item.train_set}/windows
      --splits data/processed/experiments/train-${item.train_set}/splits.parquet
      --out models/joint/${item.train_set}/${item.run} --checkpoints checkpoints/joint/${item.train_set}/${item.run}
    deps:
      - pipeline/train.py
      - src/pvi/models
      - src/pvi/train
      - src/pvi/metrics
      - data/processed/experiments/train-${item.train_set}
    params:
      - protocol
      - train
      - runs.${item.run}
    outs:
      - models/joint/${item.train_set}/${item.run}

  evaluate_joint:      # on the nuScenes test split, 1 s observation
    matrix:
      train_set: [nuscenes, nuscenes+europvi]
      run: ${joint.runs}
    cmd: >-
      python pipeline/evaluate.py --dataset ${item.train_set} --run ${item.run}
      --model models/joint/${item.train_set}/${item.run}
      --windows data/processed/experiments/joint-nuscenes/windows
      --splits data/processed/nuscenes/splits.parquet
      --experiment joint --eval-dataset nuscenes
      --out reports/metrics/joint/${item.train_set}-${item.run}.json
    deps:
      - pipeline/evaluate.py
      - src/pvi/metrics
      - src/pvi/models
      - src/pvi/train
      - models/joint/${item.train_set}/${item.run}
      - data/processed/experiments/joint-nuscenes/windows
      - data/processed/nuscenes/splits.parquet
    params:
      - seed
      - protocol
      - evaluate
      - joint
      - runs.${item.run}
    metrics:
      - reports/metrics/joint/${item.train_set}-${item.run}.json:
          cache: false
    outs:
      - reports/metrics/joint/${item.train_set}-${item.run}.targets.parquet

  train_transfer:      # the like-with-like reference: trained on the Euro-PVI @ 2 Hz windows themselves
    foreach: ${transfer.runs}
    do:
      cmd: >-
        python pipeline/train.py --dataset europvi_2hz --run ${item}
        --windows data/processed/experiments/europvi_2hz/windows
        --splits data/processed/europvi/splits.parquet
        --out models/transfer/europvi_2hz/${item} --checkpoints checkpoints/transfer/europvi_2hz/${item}
      deps:
        - pipeline/train.py
        - src/pvi/models
        - src/pvi/train
        - src/pvi/metrics
        - data/processed/experiments/europvi_2hz/windows
        - data/processed/europvi/splits.parquet
      params:
        - protocol
        - train
        - runs.${item}
      outs:
        - models/transfer/europvi_2hz/${item}

  train_transfer_nuscenes:   # the transferred arm: trained on nuScenes windows with the 2 Hz test windows' observation
    foreach: ${transfer.runs}
    do:
      cmd: >-
        python pipeline/train.py --dataset nuscenes --run ${item}
        --windows data/processed/experiments/transfer-nuscenes/windows
        --splits data/processed/nuscenes/splits.parquet
        --out models/transfer/nuscenes/${item} --checkpoints checkpoints/transfer/nuscenes/${item}
      deps:
        - pipeline/train.py
        - src/pvi/models
        - src/pvi/train
        - src/pvi/metrics
        - data/processed/experiments/transfer-nuscenes/windows
        - data/processed/nuscenes/splits.parquet
      params:
        - protocol
        - train
        - runs.${item}
      outs:
        - models/transfer/nuscenes/${item}

  evaluate_transfer:   # on the Euro-PVI test split at 2 Hz: trained on nuScenes, and (the reference) on Euro-PVI @ 2 Hz
    matrix:
      train_set: [nuscenes, europvi_2hz]
      run: ${transfer.runs}
    cmd: >-
      python pipeline/evaluate.py --dataset ${item.train_set} --run ${item.run}
      --model models/transfer/${item.train_set}/${item.run}
      --windows data/processed/experiments/europvi_2hz/windows
      --splits data/processed/europvi/splits.parquet
      --experiment transfer --eval-dataset europvi_2hz
      --out reports/metrics/transfer/${item.train_set}-${item.run}.json
    deps:
      - pipeline/evaluate.py
      - src/pvi/metrics
      - src/pvi/models
      - src/pvi/train
      - models/transfer/${item.train_set}/${item.run}
      - data/processed/experiments/europvi_2hz/windows
      - data/processed/europvi/splits.parquet
    params:
      - seed
      - protocol
      - evaluate
      - transfer
      - runs.${item.run}
    metrics:
      - reports/metrics/transfer/${item.train_set}-${item.run}.json:
          cache: false
    outs:
      - reports/metrics/transfer/${item.train_set}-${item.run}.targets.parquet

  # ---- dose-response (params dose, pvi.experiments.dose; README "Experiments"): the Euro-PVI simulator at each
  # ego_reaction_gain of dose.gains, through the same scripts into folders of its own (dataset europvi_g<gain>)
  dose_simulate:
    matrix:
      gain: ${dose.gains}
    cmd: >-
      python pipeline/simulate.py --dataset europvi --ego-reaction-gain ${item.gain}
      --out data/raw/dose/europvi_g${item.gain}
    deps:
      - pipeline/simulate.py
      - src/pvi/sim
      - src/pvi/experiments/dose.py
      - src/pvi/sensors/geometry.py
      - src/pvi/data/splits.py
      - data/europvi_val_ids.json
    params:
      - seed
      - datasets.europvi.val_ids
      - simulate.europvi
      - dose.simulate
    outs:
      - data/raw/dose/europvi_g${item.gain}

  dose_effect:         # the ego's counterfactual effect on the agents of that simulation (the dose given)
    matrix:
      gain: ${dose.gains}
    cmd: >-
      python pipeline/effect.py --ego-reaction-gain ${item.gain}
      --out reports/metrics/dose/effect/europvi_g${item.gain}.json
    deps:
      - pipeline/effect.py
      - src/pvi/sim
      - src/pvi/experiments/dose.py
      - data/europvi_val_ids.json
    params:
      - seed
      - datasets.europvi.val_ids
      - simulate.europvi
      - dose.simulate
      - dose.effect
      - report.claims.confidence
    metrics:
      - reports/metrics/dose/effect/europvi_g${item.gain}.json:
          cache: false

  dose_ingest:
    matrix:
      gain: ${dose.gains}
    cmd: >-
      python pipeline/ingest.py --dataset europvi --raw data/raw/dose/europvi_g${item.gain}
      --out data/interim/dose/europvi_g${item.gain}
    deps:
      - pipeline/ingest.py
      - src/pvi/formats
      - src/pvi/data/schema.py
      - data/raw/dose/europvi_g${item.gain}
    params:
      - datasets.europvi
      - ingest
    outs:
      - data/interim/dose/europvi_g${item.gain}

  dose_extract:
    matrix:
      gain: ${dose.gains}
    cmd: >-
      python pipeline/extract.py --dataset europvi --interim data/interim/dose/europvi_g${item.gain}
      --out data/processed/dose/europvi_g${item.gain}/windows
    deps:
      - pipeline/extract.py
      - src/pvi/data/extract.py
      - src/pvi/data/tracks.py
      - src/pvi/data/interaction.py
      - src/pvi/data/schema.py
      - src/pvi/data/windows.py
      - data/interim/dose/europvi_g${item.gain}
    params:
      - extract.europvi
      - extract.protocols
      - extract.keep_classes
      - extract.dt_rel_tolerance
      - extract.clock_tolerance_steps
      - extract.position_resolution_m
      - extract.max_sequence_frames
      - extract.max_sequence_mib
      - extract.plausible_step_s
    outs:
      - data/processed/dose/europvi_g${item.gain}/windows

  dose_split:
    matrix:
      gain: ${dose.gains}
    cmd: >-
      python pipeline/split.py --dataset europvi --interim data/interim/dose/europvi_g${item.gain}
      --out data/processed/dose/europvi_g${item.gain}/splits.parquet
    deps:
      - pipeline/split.py
      - src/pvi/data/splits.py
      - data/interim/dose/europvi_g${item.gain}
      - data/europvi_val_ids.json
    params:
      - seed
      - split
      - datasets.europvi.val_ids
    outs:
      - data/processed/dose/europvi_g${item.gain}/splits.parquet

  dose_train:
    matrix:
      gain: ${dose.gains}
      run: ${dose.runs}
    cmd: >-
      python pipeline/train.py --dataset europvi_g${item.gain} --run ${item.run}
      --windows data/processed/dose/europvi_g${item.gain}/windows
      --splits data/processed/dose/europvi_g${item.gain}/splits.parquet
      --out models/dose/europvi_g${item.gain}/${item.run}
      --checkpoints checkpoints/dose/europvi_g${item.gain}/${item.run} --train-section dose.train
    deps:
      - pipeline/train.py
      - src/pvi/models
      - src/pvi/train
      - src/pvi/metrics
      - data/processed/dose/europvi_g${item.gain}/windows
      - data/processed/dose/europvi_g${item.gain}/splits.parquet
    params:
      - protocol
      - train
      - dose.train
      - runs.${item.run}
    outs:
      - models/dose/europvi_g${item.gain}/${item.run}

  dose_evaluate:
    matrix:
      gain: ${dose.gains}
      run: ${dose.runs}
    cmd: >-
      python pipeline/evaluate.py --dataset europvi_g${item.gain} --run ${item.run}
      --model models/dose/europvi_g${item.gain}/${item.run}
      --windows data/processed/dose/europvi_g${item.gain}/windows
      --splits data/processed/dose/europvi_g${item.gain}/splits.parquet
      --experiment dose --out reports/metrics/dose/europvi_g${item.gain}-${item.run}.json
    deps:
      - pipeline/evaluate.py
      - src/pvi/metrics
      - src/pvi/models
      - src/pvi/train
      - models/dose/europvi_g${item.gain}/${item.run}
      - data/processed/dose/europvi_g${item.gain}/windows
      - data/processed/dose/europvi_g${item.gain}/splits.parquet
    params:
      - seed
      - protocol
      - evaluate
      - runs.${item.run}
    metrics:
      - reports/metrics/dose/europvi_g${item.gain}-${item.run}.json:
          cache: false
    outs:
      - reports/metrics/dose/europvi_g${item.gain}-${item.run}.targets.parquet

  report:
    cmd: >-
      python pipeline/report.py --metrics reports/metrics --stats reports/dataset_stats.json
      --interim data/interim --processed data/processed --tables reports/tables
      --figures reports/figures/report --plots reports/plots --report reports/REPORT.md
    deps:
      - pipeline/report.py
      - src/pvi/report
      - profiles/paper.yaml           # the release schedules the Budget table compares with
      - src/pvi/train/tracking.py
      - src/pvi/train/evaluation.py   # load_model (qualitative figure), the per-target parquet reader
      - src/pvi/models                # sampling the qualitative examples
      - src/pvi/data                  # Fig. 2 kinematics, windows (qualitative)
      - reports/metrics
      - reports/dataset_stats.json
      - data/interim/europvi
      - data/interim/nuscenes
      - data/processed/europvi
      - data/processed/nuscenes
    params:
      - datasets
      - seed
      - protocol
      - train
      - runs
      - scene_runs
      - visual_runs
      - visual_datasets
      - evaluate
      - transfer
      - joint
      - dose
      - report
    outs:
      - reports/tables:
          cache: false
      - reports/figures/report:
          cache: false
      - reports/plots:
          cache: false
      - reports/REPORT.md:
          cache: false

# `dvc plots show` (README, "Report"): data written by the report stage.
plots:
  - reports/plots/training:
      x: step
      y: [train_loss, select_metric]
      title: Training curves (train loss, selection val FDE) per run
  - error_vs_distance:
      x: distance_m
      y:
        reports/plots/error_vs_distance.csv: [europvi_joint_beta_cvae, europvi_beta_cvae, nuscenes_joint_beta_cvae, nuscenes_beta_cvae]
      title: Fig. 6 -- Best-of-20 FDE at 3 s vs closest approach to the ego
      x_label: closest approach, bin lower edge (m)
      y_label: FDE (m)
