"""
Metadata lives in setup.cfg; this file only adds two build steps to ``build_py``.

- ``sb3_usdc_zoo.pth`` goes to the root of the build directory, so that it lands in site-packages: its one line
  ``import sb3_usdc_zoo_hook`` imports the top-level module ``sb3_usdc_zoo_hook.py`` at interpreter start, which
  registers sb3-usdc with rl-zoo3.
- The YAML files of the top-level ``hyperparams/`` folder (the source of truth) are copied into the package as
  ``sb3_usdc/hyperparams/``, where an installed ``python -m sb3_usdc.baselines`` finds them
  (:func:`sb3_usdc.baselines.default_conf_dir`).

Neither runs for an editable install, which uses the repository's files in place (the .pth aside, see
``docs/development.md``).
"""

import glob
import os

from setuptools import setup
from setuptools.command.build_py import build_py

PTH = "sb3_usdc_zoo.pth"
HYPERPARAMS = "hyperparams"


class BuildPyWithPthAndHyperparams(build_py):
    """Copy the .pth file to the root of the build directory and the hyperparams YAMLs into the package."""

    def hyperparams_files(self) -> list[tuple[str, str]]:
        """(source, destination in the build directory) of every YAML file of ``hyperparams/``."""
        return [
            (source, os.path.join(self.build_lib, "sb3_usdc", HYPERPARAMS, os.path.basename(source)))
            for source in sorted(glob.glob(os.path.join(HYPERPARAMS, "*.yml")))
        ]

    def run(self) -> None:
        super().run()
        self.copy_file(PTH, os.path.join(self.build_lib, PTH), preserve_mode=0)
        files = self.hyperparams_files()
        if not files:
            raise FileNotFoundError(f"no YAML files in {HYPERPARAMS}/: the package would ship no baselines")
        self.mkpath(os.path.dirname(files[0][1]))
        for source, destination in files:
            self.copy_file(source, destination, preserve_mode=0)

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        return [
            *super().get_outputs(include_bytecode),
            os.path.join(self.build_lib, PTH),
            *(destination for _, destination in self.hyperparams_files()),
        ]


setup(cmdclass={"build_py": BuildPyWithPthAndHyperparams})
