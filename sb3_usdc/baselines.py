"""``python -m sb3_usdc.baselines NAME --seed S --steps N [rl-zoo3 arguments]``: train one of the paper's methods.

The five methods of Table I (IV-D), each a named rl-zoo3 configuration (see ``docs/paper_mapping.md``):

=============  =========  ===================================  ===========================================
name           algorithm  configuration                        evaluated with (``python -m sb3_usdc.evaluate``)
=============  =========  ===================================  ===========================================
``pure-dsac``  DSAC       ``hyperparams/pure_dsac.yml`` (MLP)   ``--algo dsac --filter-mode off``
``dsac``       DSAC       ``hyperparams/dsac.yml``              ``--algo dsac --filter-mode off``
``usdc-nocbf`` USDC       ``hyperparams/usdc_nocbf.yml``        ``--algo usdc --filter-mode off``
``usdc``       USDC       ``hyperparams/usdc.yml`` (filter on)  ``--algo usdc --filter-mode usdc``
``dir-cbf``    USDC       the ``usdc`` runs                     ``--algo usdc --filter-mode direct``
=============  =========  ===================================  ===========================================

Runs go to ``logs/<algo>/sb3_usdc-Intersection-v0_<id>/`` (rl-zoo3's layout); extra arguments are passed to rl-zoo3.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HYPERPARAMS = Path("hyperparams")  # the repository's folder: run from the repository root, or pass --conf-dir
BASELINES = {
    "pure-dsac": ("dsac", "pure_dsac.yml", "off"),
    "dsac": ("dsac", "dsac.yml", "off"),
    "usdc-nocbf": ("usdc", "usdc_nocbf.yml", "off"),
    "usdc": ("usdc", "usdc.yml", "usdc"),
    "dir-cbf": ("usdc", "usdc.yml", "direct"),
}


def zoo_arguments(name: str, seed: int, steps: int | None, conf_dir: Path = HYPERPARAMS) -> list[str]:
    """The rl-zoo3 ``train`` arguments that train baseline ``name``."""
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}, expected one of {sorted(BASELINES)}")
    if name == "dir-cbf":
        raise ValueError("dir-cbf is not trained on its own: it evaluates the usdc runs with --filter-mode direct")
    algo, conf, _ = BASELINES[name]
    if not (conf_dir / conf).is_file():
        raise ValueError(f"{conf_dir / conf} not found: run from the repository root or pass --conf-dir")
    args = ["--algo", algo, "--env", "sb3_usdc/Intersection-v0", "--conf-file", str(conf_dir / conf), "--seed", str(seed)]
    return [*args, "-n", str(steps)] if steps else args


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("name", choices=sorted(BASELINES))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=None, help="training budget (default: the YAML's n_timesteps)")
    parser.add_argument("--conf-dir", type=Path, default=HYPERPARAMS, help="folder of the YAML files")
    args, zoo_extra = parser.parse_known_args(argv)
    try:
        zoo_args = zoo_arguments(args.name, args.seed, args.steps, args.conf_dir)
    except ValueError as error:
        parser.error(str(error))
    sys.argv = ["rl_zoo3.train", *zoo_args, *zoo_extra]
    from sb3_usdc.train import main as train

    train()


if __name__ == "__main__":
    main()
