"""rl-zoo3 integration: ``usdc`` / ``dsac`` in ``rl_zoo3.utils.ALGOS`` and Optuna samplers for ``-optimize``.

Normally done automatically when rl-zoo3 is imported (see the top-level module ``sb3_usdc_zoo_hook``); call
:func:`register` yourself if the hook is switched off, or use ``python -m sb3_usdc.train`` which does.
"""

from __future__ import annotations

import sys
from typing import Any

from sb3_usdc.dsac import DSAC
from sb3_usdc.usdc import USDC


class ZooUSDC(USDC):
    """
    :class:`~sb3_usdc.usdc.USDC` as registered in rl-zoo3: a model loaded through it also becomes the process-default
    estimator of safety filters that have none. rl-zoo3's ``enjoy`` builds the (filtered) environment before it
    loads the model and has no way to attach the model to the filter; ``train`` is unaffected (the callback does it).
    """

    @classmethod
    def load(cls, *args: Any, **kwargs: Any) -> USDC:  # type: ignore[override]
        from sb3_usdc.safety.wrapper import set_process_default_estimator

        model = super().load(*args, **kwargs)
        set_process_default_estimator(model.uncertainty_estimator())
        return model


ALGORITHMS = {"usdc": USDC, "dsac": DSAC}
ZOO_ALGORITHMS = {"usdc": ZooUSDC, "dsac": DSAC}


def sample_dsac_params(trial: Any, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """Optuna sampler for DSAC: SAC's search space plus the number of quantiles."""
    from rl_zoo3.hyperparams_opt import sample_sac_params

    hyperparams = sample_sac_params(trial, n_actions, n_envs, additional_args)
    hyperparams["n_quantiles"] = trial.suggest_categorical("n_quantiles", [16, 25, 32, 50])
    return hyperparams


def sample_usdc_params(trial: Any, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """Optuna sampler for USDC: DSAC's search space plus the paper's ensemble and risk hyper-parameters."""
    hyperparams = sample_dsac_params(trial, n_actions, n_envs, additional_args)
    hyperparams.update(
        n_critics=trial.suggest_int("n_critics", 3, 7),
        cvar_beta=trial.suggest_float("cvar_beta", 0.05, 1.0),
        prior_scale=trial.suggest_categorical("prior_scale", [0.0, 0.5, 1.0, 3.0]),
        bootstrap_prob=trial.suggest_float("bootstrap_prob", 0.5, 1.0),
    )
    return hyperparams


def register() -> None:
    """Add USDC and DSAC to whichever rl-zoo3 registries are already imported (idempotent)."""
    utils = sys.modules.get("rl_zoo3.utils")
    if utils is not None:
        utils.ALGOS.update(ZOO_ALGORITHMS)
    hyperparams_opt = sys.modules.get("rl_zoo3.hyperparams_opt")
    if hyperparams_opt is not None:
        hyperparams_opt.HYPERPARAMS_SAMPLER.update(usdc=sample_usdc_params, dsac=sample_dsac_params)
        # turns a stored trial's raw params into hyper-parameters: SAC's converter passes our extra keys through
        hyperparams_opt.HYPERPARAMS_CONVERTER.update(
            usdc=hyperparams_opt.HYPERPARAMS_CONVERTER["sac"], dsac=hyperparams_opt.HYPERPARAMS_CONVERTER["sac"]
        )
