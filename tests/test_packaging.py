"""Packaging: what a user gets from pip install . without the checkout behind it."""

from pathlib import Path

import pytest


@pytest.mark.slow
def test_a_non_editable_install_ships_its_search_spaces_and_runs_a_sweep(tmp_path):
    """pip install . (no checkout behind it): the wheel holds the default search spaces, and the
    installed copy runs a 1-trial smoke sweep from a folder that is not the checkout."""
    import subprocess
    import sys
    import zipfile

    root = Path(__file__).resolve().parents[1]
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels), str(root)],
                   check=True, capture_output=True)
    (wheel,) = wheels.glob("mdd-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert {f"mdd/sweeps/{d}.yaml" for d in ("maze2d", "antmaze", "kitchen")} <= set(names)
    target = tmp_path / "site"  # mdd from the wheel alone; its dependencies from this environment
    env = {k: v for k, v in __import__("os").environ.items() if k != "PYTHONPATH"}
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target), str(wheel)],
                   check=True, capture_output=True, env=env)
    work = tmp_path / "elsewhere"
    work.mkdir()
    env["PYTHONPATH"] = str(target)
    where = subprocess.run([sys.executable, "-c", "import mdd; print(mdd.__file__)"], cwd=work, env=env,
                           capture_output=True, text=True, check=True).stdout.strip()
    assert where.startswith(str(target)), where  # the installed copy, not the checkout
    script = target / "bin" / "mdd-sweep"  # the console script the wheel installed
    assert script.is_file(), sorted(p.name for p in (target / "bin").iterdir()) if (target / "bin").exists() else target
    out = subprocess.run([str(script), "maze2d", "--profile", "smoke", "--tasks", "maze2d-umaze",
                          "--trials", "1", "--rungs", "1", "--no-ray", "--no-mlflow", "--out", str(work / "s")],
                         cwd=work, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "15x31" in out.stdout and "rank" in out.stdout
