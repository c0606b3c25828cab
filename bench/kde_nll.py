"""KDE NLL: ours (pvi.metrics.kde, vectorised, chunked) against Trajectron++'s ``compute_kde_nll``
(scipy ``gaussian_kde`` fitted per agent and timestep, log-pdf clipped at -20) on identical inputs.

    python bench/kde_nll.py [--trajectron-root DIR] [--agents 40] [--scipy-agents 8] [--steps 30]

``--trajectron-root``: a checkout of StanfordASL/Trajectron-plus-plus (optional; e.g. ``git archive``
of the repository's HEAD into a folder outside this project).  Its
``trajectron/evaluation/evaluation.py`` is loaded as it is, with the two modules it imports for
other functions (``utils``, ``visualization``) stubbed, and its ``compute_kde_nll`` is called per
agent with its array layout ((1, N, T, 2) samples, (T, 2) ground truth).  Without the checkout a
re-implementation of that procedure (labelled as such in the output) is used: the same scipy call
per agent and timestep.  Printed per N: seconds per agent of each, the speed-up and the largest
absolute difference of the per-agent NLL.  The scipy reference is timed on ``--scipy-agents``
agents (its cost per agent does not depend on how many there are); ours on all ``--agents``; the
two alternate for ``--rounds`` rounds and the fastest round of each counts (the load of a shared
machine changes between measurements).

``--bias``: the mean KDE NLL of a perfectly calibrated 2-D Gaussian (ground truth drawn from the
same distribution as the samples) fitted on the first n of 2000 samples, against the exact
expected NLL log(2 pi) + log(sx sy) + 1: how much fewer samples bias the published number.
"""
from __future__ import annotations

import argparse
import importlib.util
import math
import os
import sys
import time
import types
from pathlib import Path

import numpy as np
from scipy.stats import gaussian_kde

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
from pvi.metrics.kde import kde_log_density, kde_nll  # noqa: E402

LOG_PDF_MIN = -20.0  # Trajectron++'s log_pdf_lower_bound


def load_trajectron(root: Path | None):
    """(their compute_kde_nll, label)."""
    if root is None:
        return reimplemented, "re-implementation of Trajectron++'s procedure (no --trajectron-root given)"
    path = root / "trajectron" / "evaluation" / "evaluation.py"
    if not path.exists():
        raise SystemExit(f"{path}: not found (--trajectron-root must be a checkout of StanfordASL/Trajectron-plus-plus)")
    stubs = {"utils": types.ModuleType("utils"), "visualization": types.ModuleType("visualization")}
    stubs["utils"].prediction_output_to_trajectories = None  # used only by compute_batch_statistics
    for name, module in stubs.items():
        sys.modules.setdefault(name, module)
    spec = importlib.util.spec_from_file_location("trajectron_evaluation", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.compute_kde_nll, f"Trajectron++ compute_kde_nll from {path}"


def reimplemented(predicted_trajs: np.ndarray, gt_traj: np.ndarray) -> float:
    """The procedure of Trajectron++'s compute_kde_nll (written from reading it): per batch entry
    and timestep a scipy gaussian_kde of the samples, log-pdf of the ground truth clipped below at
    -20, averaged; NaN on a singular covariance."""
    total, n_t, n_b = 0.0, gt_traj.shape[0], predicted_trajs.shape[0]
    for b in range(n_b):
        for t in range(n_t):
            try:
                kde = gaussian_kde(predicted_trajs[b, :, t].T)
                total += max(float(kde.logpdf(gt_traj[t].T)[0]), LOG_PDF_MIN) / (n_t * n_b)
            except np.linalg.LinAlgError:
                return math.nan
    return -total


def problem(rng: np.random.Generator, n: int, agents: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Samples (n, A, T, 2) of trajectories whose spread grows with the horizon, correlated x/y,
    and ground truths (A, T, 2) near them (some far: clipped cells)."""
    t = np.arange(1, steps + 1) * 0.1  # (T,) seconds
    start = rng.uniform(-30, 30, size=(agents, 1, 2))
    vel = rng.uniform(-1.5, 1.5, size=(agents, 1, 2))
    mean = start + vel * t[None, :, None]  # (A, T, 2)
    angle = rng.uniform(0, np.pi, size=agents)
    rot = np.stack([np.stack([np.cos(angle), -np.sin(angle)], -1), np.stack([np.sin(angle), np.cos(angle)], -1)], -2)
    scale = (0.05 + 0.4 * t)[None, :, None] * np.array([1.0, 0.3])  # (1, T, 2)
    z = rng.normal(size=(n, agents, steps, 2)) * scale
    samples = mean[None] + np.einsum("aij,natj->nati", rot, z)
    gt = mean + rng.normal(size=(agents, steps, 2)) * scale[0] * rng.choice([1.0, 3.0, 30.0], size=(agents, 1, 1))
    return samples, gt


def compare(theirs, n: int, agents: int, scipy_agents: int, steps: int, seed: int, rounds: int) -> None:
    """Ours and theirs timed alternately for ``rounds`` rounds (the machine's load changes: the
    fastest round of each is compared)."""
    samples, gt = problem(np.random.default_rng(seed), n, agents, steps)
    k = min(scipy_agents, agents)
    t_ours, t_ref = math.inf, math.inf
    for _ in range(rounds):
        t0 = time.perf_counter()
        ours = kde_nll(kde_log_density(samples, gt, LOG_PDF_MIN), steps)  # (A,)
        t_ours = min(t_ours, time.perf_counter() - t0)
        t0 = time.perf_counter()
        ref = np.array([theirs(samples[:, a][None], gt[a]) for a in range(k)])
        t_ref = min(t_ref, time.perf_counter() - t0)
    per_ours, per_ref = t_ours / agents, t_ref / k
    diff = float(np.nanmax(np.abs(ours[:k] - ref)))
    print(f"N={n:5d}  T={steps}  ours {per_ours * 1e3:8.3f} ms/agent ({agents} agents)   "
          f"reference {per_ref * 1e3:9.2f} ms/agent ({k} agents)   speed-up x{per_ref / per_ours:7.1f}   "
          f"max |NLL diff| {diff:.2e}   (fastest of {rounds} alternating rounds)", flush=True)


def bias(seed: int, agents: int, steps: int) -> None:
    """Mean KDE NLL of a calibrated Gaussian from the first n of 2000 samples vs the exact value."""
    rng = np.random.default_rng(seed)
    sx, sy = 0.5, 0.2
    samples = rng.normal(size=(2000, agents, steps, 2)) * np.array([sx, sy])
    gt = rng.normal(size=(agents, steps, 2)) * np.array([sx, sy])
    exact = math.log(2 * math.pi) + math.log(sx * sy) + 1.0
    print(f"calibrated 2-D Gaussian (sx {sx}, sy {sy}), {agents} agents x {steps} steps: exact expected NLL {exact:.4f}")
    full = float(kde_nll(kde_log_density(samples, gt, LOG_PDF_MIN), steps).mean())
    for n in (20, 50, 100, 500, 1000, 2000):
        v = float(kde_nll(kde_log_density(samples[:n], gt, LOG_PDF_MIN), steps).mean())
        print(f"  n={n:5d}: {v:.4f}  (- exact {v - exact:+.4f}, - 2000 samples {v - full:+.4f})")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trajectron-root", type=Path, help="checkout of StanfordASL/Trajectron-plus-plus (optional)")
    ap.add_argument("--agents", type=int, default=40)
    ap.add_argument("--scipy-agents", type=int, default=8)
    ap.add_argument("--steps", type=int, default=30, help="future timesteps (Euro-PVI: 30 at 10 Hz)")
    ap.add_argument("--samples", type=int, nargs="+", default=[20, 2000])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rounds", type=int, default=3, help="alternating timing rounds (the fastest counts)")
    ap.add_argument("--bias", action="store_true", help="also print the bias of fewer samples (calibrated Gaussian)")
    args = ap.parse_args(argv)
    theirs, label = load_trajectron(args.trajectron_root)
    print(f"reference: {label}")
    print(f"load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} on {os.cpu_count()} cores "
          "(shared machine: compare the ratio of one run)", flush=True)
    for n in args.samples:
        compare(theirs, n, args.agents, args.scipy_agents, args.steps, args.seed, args.rounds)
    if args.bias:
        bias(args.seed, args.agents, args.steps)
    print(f"load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
