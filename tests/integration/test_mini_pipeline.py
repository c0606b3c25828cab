"""End to end: the real `dvc repro` on the mini profile, in a temporary copy of the repository.

Checks that every declared output exists and is sane, that a second `dvc repro` is a no-op, that
changing one model param marks only that method's stages as changed, and that forcing the data
stages again gives byte-identical outputs (same params -> same bytes).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import yaml
from mini_run import run

DATA_STAGES = [f"{s}@{d}" for d in ("europvi", "nuscenes") for s in ("simulate", "ingest", "extract", "split")]

pytestmark = pytest.mark.slow


def lock_outs(workdir: Path) -> dict[str, str]:
    """path -> md5 of every output recorded in dvc.lock."""
    lock = yaml.safe_load((workdir / "dvc.lock").read_text())
    return {o["path"]: o["md5"] for st in lock["stages"].values() for o in st.get("outs", [])}


@pytest.fixture(scope="module")
def mini_repo(mini_run_session) -> tuple[Path, dict[str, str]]:
    """The session's one mini run (tests/conftest.py)."""
    return mini_run_session.work, mini_run_session.env


def test_every_declared_output_exists(mini_repo):
    work, env = mini_repo
    lock = yaml.safe_load((work / "dvc.lock").read_text())
    stages = yaml.safe_load((work / "dvc.yaml").read_text())["stages"]
    expanded = run(["dvc", "stage", "list", "--name-only"], work, env).split()
    # every stage of dvc.yaml (matrix / foreach expanded) has run; a matrix over an empty list
    # (the visual stages while params visual_datasets is []) expands to no stage
    for name in stages:
        if not any(k == name or k.startswith(name + "@") for k in expanded):
            assert name.endswith("_visual"), f"stage {name} expands to nothing"
            continue
        assert any(k == name or k.startswith(name + "@") for k in lock["stages"]), f"stage {name} never ran"
    assert set(expanded) <= set(lock["stages"]), sorted(set(expanded) - set(lock["stages"]))
    # dvc.lock may also keep entries of stages this profile does not expand to (when the copy keeps
    # the committed lock, the default profile's, e.g. evaluate_transfer@tpp_pp): only the profile's
    # stages must have outputs
    for st_name in expanded:
        for out in lock["stages"][st_name].get("outs", []):
            assert (work / out["path"]).exists(), f"{st_name}: declared output {out['path']} is missing"


def test_outputs_are_sane(mini_repo):
    work, _ = mini_repo
    from pvi.data.windows import Windows

    for ds in ("europvi", "nuscenes"):
        w = Windows.load(work / f"data/processed/{ds}/windows")
        assert w.n_windows > 0 and w.is_target.sum() > 0, ds
        assert w.hist.shape == (w.n_agents, w.obs_len, 2)
        assert all(math.isfinite(v) for v in w.hist[w.hist_mask].ravel()), ds
        for run_name in yaml.safe_load((work / "params.yaml").read_text())["runs"]:
            metrics = json.loads((work / f"reports/metrics/{ds}/{run_name}.json").read_text())
            # displacement errors and counts are finite and >= 0 (a KDE NLL may be negative)
            values = [v for k, v in _items(metrics) if isinstance(v, (int, float)) and "nll" not in k]
            assert values and all(math.isfinite(v) and v >= 0 for v in values), (ds, run_name)
            assert any(k.endswith("fde_3s_n20") for k, _ in _items(metrics)), (ds, run_name)
    stats = json.loads((work / "reports/dataset_stats.json").read_text())
    assert {"europvi", "nuscenes"} <= set(stats)
    assert any((work / "reports/tables").glob("*.md"))


def test_every_run_is_in_mlflow_with_its_tags(mini_repo):
    work, env = mini_repo
    import mlflow

    params = yaml.safe_load((work / "params.yaml").read_text())
    client = mlflow.MlflowClient(tracking_uri=env["MLFLOW_TRACKING_URI"])
    exp = client.get_experiment_by_name("pvi")
    runs = client.search_runs([exp.experiment_id], max_results=5000)
    # in-domain evaluate runs by (dataset, run key) (names are <dataset>/<method>[+variant], README);
    # the train run is the one the evaluate run names (a joint train run may share dataset and run tags)
    evals = {f"{r.data.tags['dataset']}/{r.data.tags['run']}": r for r in runs
             if r.data.tags["stage"] == "evaluate" and r.data.tags.get("experiment") == "in_domain"
             and r.data.tags.get("protocol") == params["protocol"]}  # (not the paper_protocol stages' runs)
    by_key = {("evaluate", k): r for k, r in evals.items()}
    by_key |= {("train", k): client.get_run(r.data.tags["train_run_id"]) for k, r in evals.items()}
    tag_keys = {"dataset", "method", "run", "pp", "pv", "visual", "protocol", "seed", "git_commit", "data_hash", "params_hash"}
    for ds in params["datasets"]:
        for name, spec in params["runs"].items():
            for stage in ("train", "evaluate"):
                r = by_key.get((stage, f"{ds}/{name}"))
                assert r is not None and r.info.status == "FINISHED", (stage, ds, name)
                tags = r.data.tags
                assert tag_keys <= set(tags), (stage, ds, name, sorted(tag_keys - set(tags)))
                assert (tags["dataset"], tags["run"], tags["method"], tags["visual"]) == (ds, name, spec["method"], spec["visual"])
                assert (tags["pp"], tags["pv"]) == (str(spec["pp"]).lower(), str(spec["pv"]).lower())
                seeds = (spec.get("train") or {}).get("seeds", params["train"]["seeds"])
                assert int(tags["seed"]) in seeds and tags["protocol"] == params["protocol"]
                assert len(tags["git_commit"]) == 40 and tags["data_hash"] != "unknown"
            if spec["train"].get("max_steps", params["train"]["max_steps"]) > 0:  # trained runs log terms per validation
                train = by_key[("train", f"{ds}/{name}")]
                assert "train/loss" in train.data.metrics, (ds, name)
                validations = len(client.get_metric_history(train.info.run_id, "train/loss"))
                assert validations * params["train"]["val_every_steps"] >= train.data.metrics["steps"] > 0, (ds, name)


def test_paper_protocol_runs_fill_the_report_gap_section(mini_repo):
    """Issue 27 item 3: the paper_protocol runs are trained and evaluated under protocol paper, and
    REPORT.md's "leak_free vs paper protocol" section has their numbers (it said "not measured")."""
    work, env = mini_repo
    import mlflow

    params = yaml.safe_load((work / "params.yaml").read_text())
    client = mlflow.MlflowClient(tracking_uri=env["MLFLOW_TRACKING_URI"])
    exp = client.get_experiment_by_name("pvi")
    runs = client.search_runs([exp.experiment_id], "tags.protocol = 'paper' and tags.stage = 'evaluate'", max_results=5000)
    found = {(r.data.tags["dataset"], r.data.tags["run"]) for r in runs}
    expected = {(ds, run) for ds in params["datasets"] for run in params["paper_protocol"]["runs"]}
    assert expected <= found, sorted(expected - found)
    for ds, run in expected:
        config = json.loads(next((work / f"models/paper_protocol/{ds}/{run}").glob("seed_*/config.json")).read_text())
        assert config["protocol"] == "paper"
    section = (work / "reports/REPORT.md").read_text().split("## leak_free vs paper protocol")[1].split("\n## ")[0]
    assert "not measured" not in section
    for ds, run in expected:
        row = next(line for line in section.splitlines() if line.startswith(f"| {ds} | {run} |"))
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert all(math.isfinite(float(c)) for c in cells[2:]), row


def test_dose_response_stages_run_in_the_mini_profile(mini_repo):
    """Issue 27 item 1: the dose-response stages simulate, train and evaluate per gain of params
    dose.gains; the ego's counterfactual effect is exactly 0 at gain 0; the evaluations are MLflow runs
    of experiment dose on the dataset europvi_g<gain>; REPORT.md has the section with a row per gain."""
    work, env = mini_repo
    import mlflow

    from pvi.experiments.dose import dataset_name

    params = yaml.safe_load((work / "params.yaml").read_text())
    gains, runs = params["dose"]["gains"], params["dose"]["runs"]
    assert 0.0 in gains and len(gains) >= 2 and runs
    for g in gains:
        ds = dataset_name(g)
        effect = json.loads((work / f"reports/metrics/dose/effect/{ds}.json").read_text())
        assert effect["gain"] == g and effect["sequences"] == params["dose"]["effect"]["sequences"]
        if g == 0.0:
            assert effect["agent_branches"] > 0 and effect["mean_m"] == [0.0] * len(effect["horizons_s"])
        assert not any((work / f"data/raw/dose/{ds}/sensors").rglob("*.jpg"))  # dose.simulate: no camera files
        for run_name in runs:
            metrics = json.loads((work / f"reports/metrics/dose/{ds}-{run_name}.json").read_text())
            assert (metrics["experiment"], metrics["eval_dataset"], metrics["run"]) == ("dose", ds, run_name)
            assert math.isfinite(metrics["test/fde_3s_n20"]) and metrics["seeds"] == params["train"]["seeds"]
    client = mlflow.MlflowClient(tracking_uri=env["MLFLOW_TRACKING_URI"])
    exp = client.get_experiment_by_name("pvi")
    found = {(r.data.tags["dataset"], r.data.tags["run"]) for r in client.search_runs(
        [exp.experiment_id], "tags.experiment = 'dose' and tags.stage = 'evaluate'", max_results=5000)}
    assert {(dataset_name(g), r) for g in gains for r in runs} <= found
    section = (work / "reports/REPORT.md").read_text().split("## Dose-response")[1].split("\n## ")[0]
    assert "Not run in this profile" not in section
    for g in gains:
        assert any(line.startswith(f"| {g:g} |") or line.startswith(f"| {g} |") for line in section.splitlines()), (g, section)


def test_second_repro_is_a_noop(mini_repo):
    work, env = mini_repo
    out = run(["dvc", "repro"], work, env)
    assert "Running stage" not in out, out


def test_one_model_param_reruns_only_its_stages(mini_repo):
    work, env = mini_repo
    params_path = work / "params.yaml"
    original = params_path.read_text()
    params = yaml.safe_load(original)
    params["runs"]["cv_sampled"]["model"]["speed_sigma"] = 0.5
    params_path.write_text(yaml.safe_dump(params, sort_keys=False))
    try:
        status = json.loads(run(["dvc", "status", "--json"], work, env) or "{}")
    finally:
        params_path.write_text(original)
    changed = set(status)
    assert changed, "changing a model param changed nothing"
    # its in-domain stages, the experiment stages of that run (train_joint@<set>-cv_sampled,
    # train_transfer[_nuscenes]@cv_sampled, evaluate_transfer@<set>-cv_sampled, dose_train@<gain>-cv_sampled, ...
    # when the profile lists it there)
    # and the report
    allowed = {f"{s}@{d}-cv_sampled" for s in ("train", "evaluate") for d in ("europvi", "nuscenes")} | {"report"}
    experiment_stages = {c for c in changed if c.split("@")[0] in ("train_joint", "evaluate_joint", "train_transfer",
                                                                   "train_transfer_nuscenes", "evaluate_transfer",
                                                                   "dose_train", "dose_evaluate")
                         and (c.endswith("-cv_sampled") or c.endswith("@cv_sampled"))}
    unexpected = changed - allowed - experiment_stages
    assert not unexpected, f"unexpected stages changed: {sorted(unexpected)}"
    assert {"train@europvi-cv_sampled", "train@nuscenes-cv_sampled"} <= changed


def test_data_stages_are_byte_identical_when_forced(mini_repo):
    work, env = mini_repo
    before = lock_outs(work)
    run(["dvc", "repro", "--force", "--single-item", *DATA_STAGES], work, env)
    after = lock_outs(work)
    data_outs = [p for p in before if p.startswith("data/")]
    assert data_outs
    diff = [p for p in data_outs if before[p] != after[p]]
    assert not diff, f"data outputs changed bytes on a forced rerun: {diff}"


def _items(obj, prefix=""):
    """(dotted key, leaf value) pairs of a nested JSON object."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _items(v, f"{prefix}{k}.")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _items(v, f"{prefix}{i}.")
    else:
        yield prefix.rstrip("."), obj
