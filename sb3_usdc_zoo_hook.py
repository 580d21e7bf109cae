"""Registers sb3-usdc's algorithms with rl-zoo3, so that ``python -m rl_zoo3.train --algo usdc`` works unmodified.

rl-zoo3 has no plugin mechanism: ``train`` and ``enjoy`` build their ``--algo`` choices from ``rl_zoo3.utils.ALGOS``
before anything user-supplied is imported. The installed ``sb3_usdc_zoo.pth`` imports this module at interpreter
start; it only adds a finder to ``sys.meta_path`` (nothing heavy is imported). When ``rl_zoo3.utils`` or
``rl_zoo3.hyperparams_opt`` is imported later, the finder runs :func:`sb3_usdc.zoo.register` right after the module
has executed, which adds ``usdc`` and ``dsac`` to ``ALGOS`` and their Optuna samplers to ``HYPERPARAMS_SAMPLER``.
Whatever goes wrong while registering gives a ``RuntimeWarning``, never an error inside rl-zoo3's own import.
Set ``SB3_USDC_NO_ZOO_HOOK=1`` to switch it off.
"""

from __future__ import annotations

import importlib.machinery
import os
import sys
import warnings

TARGETS = ("rl_zoo3.utils", "rl_zoo3.hyperparams_opt")


class RegisterAfterImport:
    """A ``sys.meta_path`` finder: finds the targets with the regular path finder, registers sb3-usdc after each runs."""

    def find_spec(self, fullname, path, target=None):  # type: ignore[no-untyped-def]
        if fullname not in TARGETS:
            return None
        spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        original_exec_module = spec.loader.exec_module

        def exec_module(module):  # type: ignore[no-untyped-def]
            original_exec_module(module)
            try:
                from sb3_usdc.zoo import register

                register()
            except Exception as error:  # rl-zoo3 must import whatever goes wrong here (sb3_usdc itself broken, ...)
                warnings.warn(f"sb3-usdc could not register with rl-zoo3: {error!r}", RuntimeWarning, stacklevel=2)

        spec.loader.exec_module = exec_module  # type: ignore[method-assign]
        return spec


def install() -> None:
    """Add the finder once (idempotent)."""
    if os.environ.get("SB3_USDC_NO_ZOO_HOOK") or any(isinstance(f, RegisterAfterImport) for f in sys.meta_path):
        return
    sys.meta_path.insert(0, RegisterAfterImport())


install()
