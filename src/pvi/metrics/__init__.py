"""Evaluation metrics: Best-of-N ADE/FDE, KDE NLL, breakdowns per class and by closest approach."""
from pvi.metrics.displacement import ade_fde, best_of_n, distances, horizon_steps
from pvi.metrics.kde import kde_log_density, kde_nll
from pvi.metrics.summary import aggregate, approach_bins, per_target_errors, per_target_nll, summarize

__all__ = [
    "ade_fde", "aggregate", "approach_bins", "best_of_n", "distances", "horizon_steps", "kde_log_density", "kde_nll",
    "per_target_errors", "per_target_nll", "summarize",
]
