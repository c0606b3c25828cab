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
