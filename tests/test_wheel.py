"""A normal (non-editable) install renders: the wheel ships the shaders and the bundled data."""

import re
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_the_built_wheel_runs_the_demo_from_a_fresh_venv(tmp_path):
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels), str(ROOT)],
                   check=True, capture_output=True)
    (wheel,) = wheels.glob("drrreg-*.whl")
    env_dir = tmp_path / "env"
    venv.create(env_dir, with_pip=True)
    python = env_dir / "bin" / "python"
    subprocess.run([str(python), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)], check=True,
                   capture_output=True)
    # drrreg's dependencies from this environment; a path line does not run its .pth files, so the
    # editable install of the checkout stays out of the fresh environment
    site = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          check=True, capture_output=True, text=True).stdout.strip()
    (Path(site) / "dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    run = subprocess.run([str(python), "-m", "drrreg", "demo", "--out", str(tmp_path / "demo"), "--size", "128",
                          "--quiet"], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    where = subprocess.run([str(python), "-c", "import drrreg; print(drrreg.__file__)"], cwd=tmp_path,
                           capture_output=True, text=True).stdout
    assert str(env_dir) in where and str(ROOT) not in where
    # 128 px images: a coarse demo (0.41 deg here), but a real registration, from the installed package
    error_deg = float(re.search(r"error ([0-9.]+) deg", run.stdout).group(1))
    assert error_deg < 1.0 and (tmp_path / "demo" / "result.json").is_file(), run.stdout
