"""rl-zoo3 integration: ``usdc`` / ``dsac`` in ``rl_zoo3.utils.ALGOS`` and Optuna samplers for ``-optimize``.

Normally done automatically when rl-zoo3 is imported (see the top-level module ``sb3_usdc_zoo_hook``); call
:func:`register` yourself if the hook is switched off, or use ``python -m sb3_usdc.train`` which does.
"""

from __future__ import annotations

import sys
import warnings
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
    """
    Add USDC and DSAC to whichever rl-zoo3 registries are already imported (idempotent).

    A layout of rl-zoo3 this does not know (a registry renamed, no SAC entry to copy) gives a ``RuntimeWarning`` and
    leaves rl-zoo3 as it is: this runs inside rl-zoo3's own imports, which must never fail because of it.
    """
    try:
        _register()
    except (AttributeError, KeyError, TypeError) as error:
        warnings.warn(
            f"sb3-usdc could not register usdc / dsac with this rl-zoo3 ({type(error).__name__}: {error}); "
            "rl-zoo3 works without them",
            RuntimeWarning,
            stacklevel=2,
        )


def _register() -> None:
    utils = sys.modules.get("rl_zoo3.utils")
    hyperparams_opt = sys.modules.get("rl_zoo3.hyperparams_opt")
    # everything is looked up before anything is changed, so that a failure leaves rl-zoo3 untouched
    algos = utils.ALGOS if utils is not None else None
    if hyperparams_opt is not None:
        samplers, converters = hyperparams_opt.HYPERPARAMS_SAMPLER, hyperparams_opt.HYPERPARAMS_CONVERTER
        # turns a stored trial's raw params into hyper-parameters: SAC's converter passes our extra keys through
        sac_converter = converters["sac"]
    if algos is not None:
        algos.update(ZOO_ALGORITHMS)
    if hyperparams_opt is not None:
        samplers.update(usdc=sample_usdc_params, dsac=sample_dsac_params)
        converters.update(usdc=sac_converter, dsac=sac_converter)
