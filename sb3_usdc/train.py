"""``python -m sb3_usdc.train``: rl-zoo3's ``train`` with USDC and DSAC registered explicitly.

Takes exactly rl-zoo3's arguments (``python -m sb3_usdc.train --help``), e.g.
``python -m sb3_usdc.train --algo usdc --env sb3_usdc/Intersection-v0 --conf-file hyperparams/usdc.yml``.
Useful where the automatic hook (``sb3_usdc_zoo.pth``) is not installed, e.g. in an editable install.
"""

from __future__ import annotations


def main() -> None:
    import rl_zoo3.hyperparams_opt  # noqa: F401  (register() fills its sampler tables too)
    from rl_zoo3.train import train

    from sb3_usdc.zoo import register

    register()
    train()


if __name__ == "__main__":
    main()
