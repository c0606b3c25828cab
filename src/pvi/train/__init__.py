"""Training loop, checkpoints, seeding, MLflow tracking, and the train/evaluate stage runs.

Submodules: ``seeding``, ``tracking`` (MLflow), ``loop`` (fit, checkpoints, selection), ``runs``
(one training run of the matrix), ``evaluation`` (one evaluation run).  Importing this package does
not import MLflow.
"""
