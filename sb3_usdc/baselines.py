"""``python -m sb3_usdc.baselines NAME --seed S --steps N [rl-zoo3 arguments]``: train one of the paper's methods.

The five methods of Table I (IV-D), each a named rl-zoo3 configuration (see ``docs/paper_mapping.md``):

=============  =========  ===================================  ===========================================
name           algorithm  configuration                        evaluated with (``python -m sb3_usdc.evaluate``)
=============  =========  ===================================  ===========================================
``pure-dsac``  DSAC       ``hyperparams/pure_dsac.yml`` (MLP)   ``--algo dsac --filter-mode off``
``dsac``       DSAC       ``hyperparams/dsac.yml``              ``--algo dsac --filter-mode off``
``usdc-nocbf`` USDC       ``hyperparams/usdc_nocbf.yml``        ``--algo usdc --filter-mode off``
``usdc``       USDC       ``hyperparams/usdc.yml`` (filter on)  ``--algo usdc --filter-mode usdc`` (and its filter)
``dir-cbf``    USDC       the ``usdc`` runs                     ``--algo usdc --filter-mode direct``
=============  =========  ===================================  ===========================================

Each model is tested behind the filter it was trained behind (:func:`filter_config`): ``usdc.yml``'s filter holds no
critic vote (the from-scratch recipe of ``docs/results/scratch/README.md``, "Lever (g)"), so test its models with
``--filter-config '{"vote": false}'``.

The YAML files are the package's own (:func:`default_conf_dir`: the repository's ``hyperparams/`` from a checkout,
the copy inside an installed package otherwise), from any current directory; ``--conf-dir`` gives another folder.
Runs go to ``logs/<algo>/sb3_usdc-Intersection-v0_<id>/`` (rl-zoo3's layout); extra arguments are passed to rl-zoo3.

``--demonstrations N`` (not in the paper, off by default; label such runs "+ expert data" in every table) adds
:class:`~sb3_usdc.common.demonstrations.DemonstrationCallback` to the YAML's callbacks: N episodes of the rule-based
expert in a second buffer, half of every batch drawn from it (RLPD-style).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import yaml

from sb3_usdc.envs import ENV_ID


def default_conf_dir() -> Path:
    """
    The folder of the baselines' YAML files.

    An installed package's own copy (``sb3_usdc/hyperparams/``, copied from the repository's top-level
    ``hyperparams/`` when the wheel is built, see ``setup.py``); from a checkout or an editable install, which have
    no such copy, the repository's ``hyperparams/`` itself. Either way, whatever the current directory.
    """
    package = Path(__file__).resolve().parent
    installed = package / "hyperparams"
    return installed if installed.is_dir() else package.parent / "hyperparams"


HYPERPARAMS = default_conf_dir()
BASELINES = {
    "pure-dsac": ("dsac", "pure_dsac.yml", "off"),
    "dsac": ("dsac", "dsac.yml", "off"),
    "usdc-nocbf": ("usdc", "usdc_nocbf.yml", "off"),
    "usdc": ("usdc", "usdc.yml", "usdc"),
    "dir-cbf": ("usdc", "usdc.yml", "direct"),
}
PAPER_NAMES = {"pure-dsac": "Pure-DSAC", "dsac": "DSAC", "usdc-nocbf": "USDC w/o CBF", "usdc": "USDC", "dir-cbf": "Dir-CBF"}
"""The methods' names in the paper's Table I (the keys of :data:`sb3_usdc.metrics.PAPER_TABLE_I`)."""


def hyperparameters(name: str, conf_dir: Path = HYPERPARAMS) -> dict[str, Any]:
    """
    The intersection's section of baseline ``name``'s YAML file (``dir-cbf``: the ``usdc`` runs' file).

    :param name: one of :data:`BASELINES`
    :param conf_dir: folder of the YAML files
    :raises ValueError: for an unknown name or a missing file
    """
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}, expected one of {sorted(BASELINES)}")
    path = conf_dir / BASELINES[name][1]
    if not path.is_file():
        raise ValueError(f"{path} not found: pass --conf-dir, the folder of the YAML files")
    return yaml.safe_load(path.read_text())[ENV_ID]


def filter_config(name: str, conf_dir: Path = HYPERPARAMS) -> dict[str, Any]:
    """
    The keyword arguments but ``mode`` of the :class:`~sb3_usdc.safety.HOCBFSafetyFilter` in baseline ``name``'s
    ``env_wrapper`` (``{}`` without one): the filter its models were trained behind, which they are tested behind
    (``python -m sb3_usdc.table1``; ``python -m sb3_usdc.evaluate --filter-config`` by hand).

    :param name: one of :data:`BASELINES` (``dir-cbf``: the ``usdc`` runs' file)
    :param conf_dir: folder of the YAML files
    """
    wrappers = hyperparameters(name, conf_dir).get("env_wrapper") or []
    for entry in wrappers if isinstance(wrappers, list) else [wrappers]:
        if isinstance(entry, dict):
            for path, kwargs in entry.items():
                if path.rsplit(".", 1)[-1] == "HOCBFSafetyFilter":
                    return {key: value for key, value in (kwargs or {}).items() if key != "mode"}
    return {}


def zoo_arguments(name: str, seed: int, steps: int | None, conf_dir: Path = HYPERPARAMS, demonstrations: int = 0) -> list[str]:
    """
    The rl-zoo3 ``train`` arguments that train baseline ``name``.

    :param name: one of :data:`BASELINES` but ``dir-cbf``
    :param seed: training seed
    :param steps: training budget in environment steps (``None``: the YAML's ``n_timesteps``)
    :param conf_dir: folder of the YAML files
    :param demonstrations: episodes of expert demonstrations mixed into every batch (0: none, the paper's setting)
    """
    if name == "dir-cbf":
        raise ValueError("dir-cbf is not trained on its own: it evaluates the usdc runs with --filter-mode direct")
    settings = hyperparameters(name, conf_dir)
    algo, conf, _ = BASELINES[name]
    args = ["--algo", algo, "--env", "sb3_usdc/Intersection-v0", "--conf-file", str(conf_dir / conf), "--seed", str(seed)]
    if steps:
        args += ["-n", str(steps)]
    if demonstrations < 0:
        raise ValueError(f"demonstrations must be >= 0, got {demonstrations}")
    if demonstrations:
        callbacks = settings.get("callback") or []
        callbacks = callbacks if isinstance(callbacks, list) else [callbacks]
        demo = {"sb3_usdc.common.demonstrations.DemonstrationCallback": {"n_episodes": demonstrations}}
        args += ["-params", f"callback:{[*callbacks, demo]!r}"]  # rl-zoo3 evaluates the value
    return args


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("name", choices=sorted(BASELINES))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=None, help="training budget (default: the YAML's n_timesteps)")
    parser.add_argument(
        "--conf-dir", type=Path, default=HYPERPARAMS, help=f"folder of the YAML files (default: {HYPERPARAMS})"
    )
    parser.add_argument(
        "--demonstrations", type=int, default=0, help="episodes of expert data mixed into every batch (not in the paper)"
    )
    args, zoo_extra = parser.parse_known_args(argv)
    try:
        zoo_args = zoo_arguments(args.name, args.seed, args.steps, args.conf_dir, args.demonstrations)
    except ValueError as error:
        parser.error(str(error))
    for flag in ("-params", "--hyperparams"):
        if flag in zoo_extra and "-params" in zoo_args:  # one -params list: rl-zoo3 keeps only the last one given
            i = zoo_args.index("-params")
            zoo_extra.insert(zoo_extra.index(flag) + 1, zoo_args[i + 1])
            del zoo_args[i : i + 2]
    sys.argv = ["rl_zoo3.train", *zoo_args, *zoo_extra]
    from sb3_usdc.train import main as train

    train()


if __name__ == "__main__":
    main()
