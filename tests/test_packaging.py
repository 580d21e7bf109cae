"""The package finds its own hyperparams YAMLs, from a checkout and from a real (non-editable) build."""

import os
import shutil
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
YAMLS = sorted(path.name for path in (ROOT / "hyperparams").glob("*.yml"))
# what a build needs from the repository (the rest is documentation, tests, results)
BUILD_FILES = ["setup.py", "setup.cfg", "pyproject.toml", "MANIFEST.in", "README.md", "LICENSE", "sb3_usdc_zoo.pth",
               "sb3_usdc_zoo_hook.py", "hyperparams", "sb3_usdc"]  # fmt: skip


def test_baselines_find_the_repositorys_yamls_from_any_directory(tmp_path, monkeypatch):
    import sb3_usdc.train
    from sb3_usdc.baselines import default_conf_dir, main, zoo_arguments

    monkeypatch.chdir(tmp_path)  # no hyperparams/ here
    assert default_conf_dir() == ROOT / "hyperparams"  # a checkout has no copy inside the package
    args = zoo_arguments("usdc", 0, None, demonstrations=5)
    assert args[args.index("--conf-file") + 1] == str(ROOT / "hyperparams" / "usdc.yml")
    seen = []
    monkeypatch.setattr(sb3_usdc.train, "main", lambda: seen.append(list(sys.argv)))
    main(["dsac", "--seed", "1"])
    assert seen[0][seen[0].index("--conf-file") + 1] == str(ROOT / "hyperparams" / "dsac.yml")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "dsac.yml").write_text((ROOT / "hyperparams" / "dsac.yml").read_text())
    main(["dsac", "--conf-dir", "mine"])  # --conf-dir still overrides
    assert seen[1][seen[1].index("--conf-file") + 1] == str(Path("mine") / "dsac.yml")
    with pytest.raises(SystemExit):
        main(["usdc", "--conf-dir", "mine"])  # mine/usdc.yml is missing


def build(command: str, source: Path, out: Path) -> Path:
    """Run setuptools' PEP 517 hook ``command`` (``build_sdist`` / ``build_wheel``) in ``source``; the built file."""
    script = f"from setuptools import build_meta; print(build_meta.{command}({str(out)!r}))"
    result = subprocess.run([sys.executable, "-c", script], cwd=source, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    return out / result.stdout.split()[-1]


def test_a_wheel_built_from_the_sdist_ships_the_yamls_and_the_installed_package_uses_them(tmp_path):
    # a copy of the repository, so that the build's egg-info and build/ stay out of the working tree
    source = tmp_path / "source"
    source.mkdir()
    for name in BUILD_FILES:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, source / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(ROOT / name, source / name)
    (tmp_path / "dist").mkdir()
    sdist = build("build_sdist", source, tmp_path / "dist")
    with tarfile.open(sdist) as archive:
        archive.extractall(tmp_path / "unpacked", filter="data")
    unpacked = tmp_path / "unpacked" / sdist.name.removesuffix(".tar.gz")
    wheel = build("build_wheel", unpacked, tmp_path / "dist")  # pip builds an sdist's wheel this way
    with zipfile.ZipFile(wheel) as archive:
        names = archive.namelist()
        for yml in YAMLS:
            assert archive.read(f"sb3_usdc/hyperparams/{yml}") == (ROOT / "hyperparams" / yml).read_bytes()
        archive.extractall(tmp_path / "site")
    assert "sb3_usdc_zoo.pth" in names and "sb3_usdc_zoo_hook.py" in names
    assert sorted(name.split("/")[-1] for name in names if name.startswith("sb3_usdc/hyperparams/")) == YAMLS

    # the unpacked wheel as the installed package, run from a directory without hyperparams/
    script = "import sb3_usdc.baselines as b; args = b.zoo_arguments('usdc', 0, None); print(b.__file__, *args)"
    env = {**os.environ, "PYTHONPATH": str(tmp_path / "site")}
    result = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr[-3000:]
    module, *args = result.stdout.split()
    conf = args[args.index("--conf-file") + 1]
    assert Path(module).parent == tmp_path / "site" / "sb3_usdc"  # the installed copy, not the checkout
    assert Path(conf) == tmp_path / "site" / "sb3_usdc" / "hyperparams" / "usdc.yml"
