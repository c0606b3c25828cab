# Tolerances of the CI regression check (tests/regression/test_mini_regression.py, README
# "Regression check").  The mini run is deterministic on CPU (two runs give identical metrics and
# byte-identical data), so the only slack needed is for platform float differences below the
# metrics JSON precision (1e-4) -- tight on purpose.
metrics:
  # A metric (ade/fde/nll, their spread over seeds) FAILS when |new - baseline| > max(abs, rel * |baseline|):
  # worse AND better (an unexplained improvement may be a future leak); rebaseline on purpose with `make baseline`.
  abs: 2.0e-4            # twice the metrics JSON rounding (1e-4 m / nats)
  rel: 1.0e-3            # 0.1 %
  # Counts (keys ending in n_targets) are data, not quality: any change fails.
  count_suffix: n_targets
stats:
  # A data statistic FAILS when |new - baseline| > max(abs, rel * |baseline|) (either direction).
  abs: 2.0e-4            # twice the dataset_stats.json rounding (stats.json_digits: 4)
  rel: 1.0e-3
report:
  # The report stage's reports/tables/claims.json: a claim's / sanity row's estimate and interval bounds FAIL
  # when they move either way by more than max(abs, rel * |baseline|); verdicts and null (unbounded) bounds must be equal.
  abs: 2.0e-4
  rel: 1.0e-3
