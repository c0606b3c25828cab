"""The explicit registry of methods: ``params.yaml`` ``runs.<run>.method`` is a key of ``MODELS``."""
from __future__ import annotations

from typing import Any

from pvi.models.base import Predictor, config_from_dict
from pvi.models.cv import ConstantVelocity, ConstantVelocitySampled
from pvi.models.cvae import CVAE
from pvi.models.joint_cvae import JointCVAE
from pvi.models.social_gan import SocialGAN
from pvi.models.sophie import SoPhie
from pvi.models.trajectron import Trajectron

MODELS: dict[str, type[Predictor]] = {
    "cv": ConstantVelocity,
    "cv_sampled": ConstantVelocitySampled,
    "cvae": CVAE,  # beta from params (1)
    "beta_cvae": CVAE,  # the same class, beta 0.1
    "joint_beta_cvae": JointCVAE,
    "trajectron_pp": Trajectron,
    "social_gan": SocialGAN,
    "sophie": SoPhie,
}


# The hyper-parameter rule, the same for every method: each method trains at its release's (or,
# without a release, its paper's) optimiser settings; the paper's own ablations of a method share
# that method's.  params.yaml ``runs.*.train.lr`` must equal these (tests/unit/test_hyperparameters.py).
RELEASED_LR: dict[str, tuple[float, str]] = {
    "joint_beta_cvae": (3.0e-3, "Joint-beta-cVAE paper appendix / release main.py"),
    "cvae": (3.0e-3, "the paper's ablation of Joint-beta-cVAE: its lr"),
    "beta_cvae": (3.0e-3, "the paper's ablation of Joint-beta-cVAE: its lr"),
    "trajectron_pp": (3.0e-3, "Trajectron++ release, nuScenes int_ee config (vehicle-pedestrian data)"),
    "social_gan": (1.0e-3, "Social-GAN release scripts/run_traj.sh (g and d learning rates)"),
    "sophie": (1.0e-3, "SoPhie paper (no released code): Adam 1e-3"),
}
HYPERPARAMETER_RULE = ("every method at its release's optimiser settings (its paper's where there is no release); "
                       "the paper's ablations of Joint-beta-cVAE (cVAE, beta-cVAE) at its lr: "
                       + ", ".join(f"{m} {lr:g}" for m, (lr, _) in RELEASED_LR.items()))


def build_model(method: str, cfg: dict[str, Any] | None, pp: bool, pv: bool, visual: str = "none") -> Predictor:
    """The model ``method`` with hyper-parameters ``cfg`` (params ``models.<method>``).

    Raises ValueError on an unknown method, an unknown/missing config field or an unsupported
    ``visual`` input.
    """
    if method not in MODELS:
        raise ValueError(f"unknown method {method!r} (known: {', '.join(sorted(MODELS))})")
    model_cls = MODELS[method]
    config = config_from_dict(model_cls.Config, cfg, owner=f"models.{method}")
    return model_cls(config, pp=pp, pv=pv, visual=visual)
