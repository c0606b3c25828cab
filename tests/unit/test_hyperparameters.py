"""One hyper-parameter rule for every method (issue 23): every learned run of params.yaml trains at
its method's released lr (pvi.models.registry.RELEASED_LR), the cVAE family at Joint-beta-cVAE's."""
from __future__ import annotations

from pathlib import Path

import yaml

from pvi.models.registry import HYPERPARAMETER_RULE, RELEASED_LR

PARAMS = yaml.safe_load((Path(__file__).resolve().parents[2] / "params.yaml").read_text())


def _learned_runs():
    for section in ("runs", "scene_runs", "visual_runs"):
        for name, spec in (PARAMS.get(section) or {}).items():
            if spec["method"] not in ("cv", "cv_sampled"):
                yield name, spec


def test_every_learned_run_trains_at_its_methods_released_lr():
    runs = dict(_learned_runs())
    assert runs, "no learned run in params.yaml"
    for name, spec in runs.items():
        lr = spec.get("train", {}).get("lr", PARAMS["train"]["lr"])
        assert lr == RELEASED_LR[spec["method"]][0], (name, lr)


def test_the_cvae_family_shares_joint_beta_cvaes_lr():
    family = {RELEASED_LR[m][0] for m in ("cvae", "beta_cvae", "joint_beta_cvae")}
    assert family == {3.0e-3}
    assert "cvae 0.003" in HYPERPARAMETER_RULE and "trajectron_pp 0.003" in HYPERPARAMETER_RULE


def test_report_names_runs_off_the_rule():
    from pvi.report.document import hyperparameter_line

    assert hyperparameter_line(PARAMS).startswith("one rule for every method")
    old = {"train": {"lr": 1e-3}, "runs": {"tpp_pp": {"method": "trajectron_pp", "train": {"lr": 1e-3}},
                                           "cvae": {"method": "cvae"}, "cv": {"method": "cv"},
                                           "jbcvae_pp": {"method": "joint_beta_cvae", "train": {"lr": 3e-3}}}}
    line = hyperparameter_line(old)
    assert line.startswith("**not one rule**: tpp_pp 0.001 (released 0.003), cvae 0.001 (released 0.003) train off")
    assert "jbcvae_pp" not in line.split(" train off")[0]


def test_report_names_the_lr_schedule_and_runs_off_it():
    from pvi.report.document import hyperparameter_line

    assert "lr schedule `cosine` for every optimiser: 50 warm-up steps, then down to 0.01 x lr" in hyperparameter_line(PARAMS)
    p = {"train": {"lr": 3e-3, "lr_schedule": "cosine", "lr_warmup_steps": 5, "lr_final_fraction": 0.1},
         "runs": {"cvae": {"method": "cvae", "train": {"lr_schedule": "release"}}, "beta_cvae": {"method": "beta_cvae"}}}
    line = hyperparameter_line(p)
    assert line.endswith("5 warm-up steps, then down to 0.1 x lr at the last step; **other schedule**: cvae (release)")
