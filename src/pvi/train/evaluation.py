"""One evaluation run (``evaluate@<dataset>-<run>``): test-split metrics to JSON and MLflow.

Loads ``<model>/config.json`` and ``<model>/model.pt`` (``weights_only=True``), draws
N = max(``evaluate.n_samples``) samples per test target with a seed derived from params ``seed``
(the smaller N use the first N samples), computes every metric of ``pvi.metrics.summarize``
(prefix ``test``) and writes them as JSON (sorted keys, floats rounded to 1e-4) together with the
``data_hash`` and ``params_hash`` strings the report uses to find the matching MLflow run.
The MLflow run ``<dataset>/<method>[+variant]`` (``tracking.run_name``, stage ``evaluate``) carries the train run's tags plus
``train_run_id`` (the latest finished train run with the same data and train params, or
``unknown``) and the experiment tags ``experiment`` / ``train_dataset`` / ``eval_dataset``.

Experiments (issue 5, section 2; README "Experiments"): ``experiment="in_domain"`` (the
evaluate matrix) requires the test windows to be the data the model was trained on (same
``data_hash``).  ``transfer`` / ``joint`` evaluate a model on another dataset's windows
(``eval_dataset``): the data check is then that the windows have the model's frame step ``dt``
and ``pred_len`` (horizons are in seconds, so in-domain and transfer numbers compare); the
evaluation's ``params_hash`` also covers the experiment's params section.  ``ethucy`` (the
ETH/UCY leave-one-out, ``pvi.experiments.ethucy``) tests on the model's own data like ``in_domain``.
"""
from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from pvi.models import build_model, sample_targets
from pvi.models.base import config_from_dict
from pvi.metrics import summarize
from pvi.params import params_hash
from pvi.train import tracking
from pvi.train.loop import MODEL_FILE, resolve_device
from pvi.train.runs import CONFIG_FILE, check_protocol, load_split, load_visual, run_spec, stage_params, write_json
from pvi.train.seeding import PURPOSE_EVALUATE, derive_seed

log = logging.getLogger(__name__)

ROUND_DIGITS = 4  # metrics JSON precision (1e-4 m): stable across platforms
IN_DOMAIN = "in_domain"
EXPERIMENTS = (IN_DOMAIN, "transfer", "joint", "ethucy")  # MLflow tag ``experiment``
SAME_DATA = (IN_DOMAIN, "ethucy")  # experiments that test on the data the model was trained on
PARAMS_SECTION = {"transfer": "transfer", "joint": "joint", "ethucy": "ethucy_experiment"}


@dataclass
class EvaluateConfig:
    """params ``evaluate``."""

    n_samples: list[int]  # Best-of-N sample counts; max(n_samples) are drawn
    horizons_s: list[float]  # seconds after the last observed frame
    best_of: str  # agent (per-agent minimum) | scene (Social-GAN's scene-joint minimum)
    nll_log_pdf_min: float  # KDE log-density clip (Trajectron++: -20)
    distance_bins_m: list[float]  # closest-approach bin edges for the error-vs-distance breakdown
    batch_size: int  # windows per batch
    device: str  # cpu | cuda


def load_model(model_dir: str | Path, device: torch.device) -> tuple[Any, dict[str, Any]]:
    """The trained model of ``model_dir`` and its config.json."""
    model_dir = Path(model_dir)
    cfg_path, weights = model_dir / CONFIG_FILE, model_dir / MODEL_FILE
    for path in (cfg_path, weights):
        if not path.exists():
            raise FileNotFoundError(f"{path}: missing (run the train stage)")
    try:
        config = json.loads(cfg_path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{cfg_path}: not valid JSON ({exc})") from exc
    for key in ("method", "cfg", "pp", "pv", "visual", "protocol", "dataset", "run", "params_hash", "data_hash"):
        if key not in config:
            raise ValueError(f"{cfg_path}: field {key!r} missing")
    model = build_model(config["method"], config["cfg"], config["pp"], config["pv"], config["visual"])
    model.load_state_dict(torch.load(weights, weights_only=True, map_location=device))
    return model.to(device), config


def rounded(metrics: dict[str, float]) -> dict[str, float | int]:
    return {k: (v if isinstance(v, int) else round(float(v), ROUND_DIGITS)) for k, v in metrics.items()}


def evaluate_run(
    dataset: str,
    run: str,
    model_dir: str | Path,
    windows_dir: str | Path,
    splits_path: str | Path,
    out_json: str | Path,
    params: dict[str, Any],
    experiment: str = IN_DOMAIN,
    eval_dataset: str | None = None,
    features_dir: str | Path | None = None,
) -> dict[str, Any]:
    """Evaluate run ``run`` trained on ``dataset`` on the test split of ``windows_dir`` (dataset
    ``eval_dataset``, default ``dataset``); returns what was written to ``out_json``.
    ``features_dir``: the render stage's folder, for runs whose ``visual`` is not none."""
    import mlflow

    out_json = Path(out_json)
    if experiment not in EXPERIMENTS:
        raise ValueError(f"experiment {experiment!r} unknown (known: {', '.join(EXPERIMENTS)})")
    eval_dataset = eval_dataset or dataset
    spec = run_spec(params, run)  # checks the run exists in params
    protocol = check_protocol(params["protocol"])
    seed = int(params["seed"])
    ecfg = config_from_dict(EvaluateConfig, params["evaluate"], owner="evaluate")
    device = resolve_device(ecfg.device, "evaluate.device")
    model, config = load_model(model_dir, device)
    if (config["dataset"], config["run"], config["protocol"]) != (dataset, run, protocol):
        raise ValueError(
            f"{Path(model_dir) / CONFIG_FILE}: model of {config['dataset']}/{config['run']} ({config['protocol']}), "
            f"asked to evaluate {dataset}/{run} ({protocol})"
        )
    visual = load_visual(spec, run, features_dir)
    data_hash = tracking.data_hash(windows_dir, splits_path, features_dir)
    if experiment in SAME_DATA and data_hash != config["data_hash"]:
        raise ValueError(f"{Path(model_dir) / CONFIG_FILE}: trained on data {config['data_hash']}, "
                         f"windows/splits now hash to {data_hash} (re-run the train stage)")
    test_w = load_split(windows_dir, splits_path, "test", protocol)
    if experiment not in SAME_DATA:
        check_transfer_data(config, test_w, Path(model_dir) / CONFIG_FILE, windows_dir)
    tgt = test_w.is_target
    if not tgt.any():
        raise ValueError(f"{windows_dir}: the test split of {splits_path} has no target agent")
    if "closest_approach" not in test_w.agents.columns:
        raise ValueError(f"{windows_dir}/agents.parquet: column 'closest_approach' missing")

    samples = sample_targets(
        model, test_w, protocol, max(ecfg.n_samples), ecfg.batch_size,
        derive_seed(seed, PURPOSE_EVALUATE), device, desc=f"evaluate {dataset}/{run}", visual=visual,
    )  # (N, T, pred_len, 2)
    metrics = rounded(summarize(
        samples, test_w.fut[tgt], test_w.cls[tgt], test_w.agents["window"].to_numpy()[tgt],
        dt=test_w.dt, n_samples=ecfg.n_samples, horizons_s=ecfg.horizons_s, prefix="test",
        best_of=ecfg.best_of, log_pdf_min=ecfg.nll_log_pdf_min, clock_tolerance_steps=test_w.clock_tolerance_steps,
        closest_approach=test_w.agents["closest_approach"].to_numpy(dtype=float)[tgt],
        distance_bins_m=ecfg.distance_bins_m,
    ))
    hashed = stage_params(params, "evaluate", run)
    if experiment in PARAMS_SECTION:
        section = PARAMS_SECTION[experiment]
        if section not in params:
            raise KeyError(f"params.yaml: section {section!r} missing (experiment {experiment})")
        hashed[section] = params[section]
    eval_hash = params_hash(hashed)
    result: dict[str, Any] = {**metrics, "data_hash": data_hash, "params_hash": eval_hash}
    write_json(out_json, result)
    log.info("wrote %s (%d metrics, %d targets)", out_json, len(metrics), int(tgt.sum()))

    experiment_id = tracking.setup_experiment()
    train_run = tracking.find_latest_run(experiment_id, {
        "stage": "train", "dataset": dataset, "run": run, "data_hash": config["data_hash"],
        "params_hash": config["params_hash"],
    })
    tags = tracking.run_tags({**config, "dataset": eval_dataset, "data_hash": data_hash},
                             stage="evaluate", params_hash=eval_hash)
    tags.update(experiment=experiment, train_dataset=dataset, eval_dataset=eval_dataset)
    tags["train_run_id"] = train_run.info.run_id if train_run else "unknown"
    if train_run is None:
        log.warning("no finished MLflow train run for %s/%s with data %s: train_run_id=unknown",
                    dataset, run, config["data_hash"])
    name = tracking.run_name(config, dataset=eval_dataset, trained_on=None if experiment in SAME_DATA else dataset)
    with mlflow.start_run(experiment_id=experiment_id, run_name=name, tags=tags) as active:
        mlflow.log_params(tracking.flatten({"evaluate": asdict(ecfg), "cfg": config["cfg"], "seed": seed}))
        mlflow.log_metrics({k: float(v) for k, v in metrics.items()})
        mlflow.log_artifact(str(out_json))
        log.info("MLflow evaluate run %s", active.info.run_id)
    return result


def check_transfer_data(config: dict[str, Any], test_w: Any, cfg_path: Path, windows_dir: str | Path) -> None:
    """A model evaluated on other data needs windows at its frame step and prediction length.

    Both frame steps are measured (real clocks drift): they are the same step when over the whole
    predicted horizon they differ by at most the windows' clock tolerance (a fraction of a step)."""
    from pvi.data.windows import same_frame_step

    for key in ("dt", "pred_len"):
        if config.get(key) is None:
            raise ValueError(f"{cfg_path}: field {key!r} missing")
    if int(config["pred_len"]) != int(test_w.pred_len):
        raise ValueError(f"{windows_dir}: windows have pred_len={test_w.pred_len}, the model of {cfg_path} was "
                         f"trained with pred_len={config['pred_len']} (extract the evaluation data to match)")
    if not same_frame_step(float(config["dt"]), float(test_w.dt), int(test_w.pred_len), test_w.clock_tolerance_steps):
        raise ValueError(f"{windows_dir}: windows have dt={test_w.dt}, the model of {cfg_path} was trained with "
                         f"dt={config['dt']}: more than the clock tolerance of "
                         f"{test_w.clock_tolerance_steps} of a step apart over {test_w.pred_len} steps "
                         f"(resample / extract the evaluation data to match)")
