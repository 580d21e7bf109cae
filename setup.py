"""Metadata lives in setup.cfg; this file only ships ``sb3_usdc_zoo.pth`` (see ``sb3_usdc/_zoo_hook.py``)."""

import os

from setuptools import setup
from setuptools.command.build_py import build_py

PTH = "sb3_usdc_zoo.pth"


class BuildPyWithPth(build_py):
    """Copy the .pth file to the root of the build directory, so that it lands in site-packages."""

    def run(self) -> None:
        super().run()
        self.copy_file(PTH, os.path.join(self.build_lib, PTH), preserve_mode=0)

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        return [*super().get_outputs(include_bytecode), os.path.join(self.build_lib, PTH)]


setup(cmdclass={"build_py": BuildPyWithPth})
