# The pipeline: raw logs -> normalised tables -> windows + splits -> models -> metrics -> report.
# One stage = one script in pipeline/ (itself a dep); every path is named once, here, and passed on
# the command line.  `dvc dag` draws it.
stages:
  simulate:
    matrix:
      dataset: ${datasets}
    cmd: python pipeline/simulate.py --dataset ${item.dataset} --out data/raw/${item.dataset}
    deps:
      - pipeline/simulate.py
      - src/pvi/sim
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
        python pipeline/ingest.py --dataset ${key} --raw ${item.raw} --out data/interim/${key}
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
      - seed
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
      - seed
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

  report:
    cmd: >-
      python pipeline/report.py --metrics reports/metrics --stats reports/dataset_stats.json
      --out reports/tables
    deps:
      - pipeline/report.py
      - src/pvi/report
      - src/pvi/train/tracking.py
      - reports/metrics
      - reports/dataset_stats.json
    params:
      - runs
      - evaluate
    outs:
      - reports/tables:
          cache: false
