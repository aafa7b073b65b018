"""The built wheel installs one top-level package, ``lfd_torch``, that works outside the checkout.

The repository keeps ``envs/`` and ``trainers/`` at its top; the wheel maps them to
``lfd_torch.envs`` and ``lfd_torch.trainers``. A top-level ``envs`` or ``trainers`` in
site-packages would collide with other distributions of those import names.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

# a wheel built and installed into folders of their own: in CI, not in the default run
pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[1]


def _pip(*args: str, cwd: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "pip", *args, "-q", "--disable-pip-version-check"],
        cwd=cwd,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr[-3000:]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # A copy of the sources: a stale build/ folder in the checkout would leak into the wheel.
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy2(ROOT / name, src / name)
    for package in ("lfd_torch", "envs", "trainers"):
        shutil.copytree(ROOT / package, src / package, ignore=shutil.ignore_patterns("__pycache__"))
    out = tmp_path_factory.mktemp("wheel")
    # no build isolation: the dev extra brings setuptools and wheel, and nothing is downloaded
    _pip("wheel", str(src), "--no-deps", "--no-build-isolation", "-w", str(out), cwd=out)
    (built,) = out.glob("lfd_torch-*.whl")
    return built


@pytest.fixture(scope="module")
def installed(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The wheel's files in a target folder of their own (dependencies come from this venv)."""
    target = tmp_path_factory.mktemp("site")
    _pip("install", str(wheel), "--no-deps", "--target", str(target), cwd=target)
    return target


def _outside(installed: Path, tmp_path: Path, *argv: str) -> subprocess.CompletedProcess[str]:
    """Run python from a folder outside the checkout, with only the wheel's lfd_torch importable."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(installed)
    return subprocess.run(
        [sys.executable, *argv], cwd=tmp_path, env=env, capture_output=True, text=True
    )


def test_the_wheel_has_one_top_level_package(wheel: Path) -> None:
    from lfd_torch import __version__

    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
    top = {name.split("/", 1)[0] for name in names}
    assert top == {"lfd_torch", f"lfd_torch-{__version__}.dist-info"}, sorted(top)
    for module in [
        "lfd_torch/envs/__init__.py",
        "lfd_torch/envs/garnet_env.py",
        "lfd_torch/trainers/__init__.py",
        "lfd_torch/trainers/rcal.py",
        "lfd_torch/experiments/runner.py",
        "lfd_torch/py.typed",
        "lfd_torch/envs/py.typed",
        "lfd_torch/trainers/py.typed",
    ]:
        assert module in names, module
    # nothing from the checkout that is not the library
    assert not [n for n in names if re.match(r"lfd_torch/(tests|scripts|docs)/", n)]


def test_the_version_is_one_number(wheel: Path) -> None:
    from lfd_torch import __version__

    pyproject = (ROOT / "pyproject.toml").read_text()
    assert f'version = "{__version__}"' in pyproject
    assert wheel.name.startswith(f"lfd_torch-{__version__}-")


def test_the_installed_package_imports_and_registers_outside_the_checkout(
    installed: Path, tmp_path: Path
) -> None:
    code = """
import json, gymnasium
import lfd_torch, lfd_torch.envs, lfd_torch.trainers
env = gymnasium.make("lfd/Garnet-v0", n_dims=2)
obs, info = env.reset(seed=0)
missing = []
for old in ("envs", "trainers"):
    try:
        __import__(old)
    except ModuleNotFoundError:
        missing.append(old)
print(json.dumps({
    "lfd_torch": lfd_torch.__file__,
    "envs": lfd_torch.envs.__file__,
    "trainers": lfd_torch.trainers.__file__,
    "entry_point": gymnasium.spec("lfd/Garnet-v0").entry_point,
    "env": type(env.unwrapped).__module__,
    "missing": missing,
}))
"""
    done = _outside(installed, tmp_path, "-c", code)
    assert done.returncode == 0, done.stderr[-3000:]
    found = json.loads(done.stdout.strip().splitlines()[-1])
    for key in ("lfd_torch", "envs", "trainers"):
        assert Path(found[key]).is_relative_to(installed), (key, found[key])
    assert found["entry_point"] == "lfd_torch.envs.garnet_env:GarnetEnv"
    assert found["env"] == "lfd_torch.envs.garnet_env"
    assert found["missing"] == ["envs", "trainers"]  # the old names are gone


def test_the_cli_and_the_readme_api_run_outside_the_checkout(
    installed: Path, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    done = _outside(
        installed, tmp_path, "-m", "lfd_torch.train", "--steps", "5", "--out", str(out),
        "--no-progress",
    )
    assert done.returncode == 0, done.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    assert 0.0 <= metrics["T"] <= 2.0

    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, flags=re.S)
    script = tmp_path / "readme_blocks.py"
    script.write_text("\n".join(blocks))
    done = _outside(installed, tmp_path, str(script))
    assert done.returncode == 0, done.stderr[-3000:]
