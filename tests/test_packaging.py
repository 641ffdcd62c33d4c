"""Issue 26, case 11: a wheel built from the project carries the shipped checkpoints, so an installed
``ctxctrl.load_controller(plant="evaporator")`` works outside the source tree."""

import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_an_installed_wheel_loads_the_shipped_controller(tmp_path):
    src = tmp_path / "src"  # a copy: building writes build/ and *.egg-info, never into the working tree
    shutil.copytree(
        ROOT,
        src,
        ignore=shutil.ignore_patterns(
            ".git",
            ".venv",
            "runs",
            "build",
            "*.egg-info",
            "__pycache__",
            ".pytest_cache",
            "results",
            "docs",
            "benchmarks",
            "tests",
        ),
    )
    dist = tmp_path / "dist"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(dist), str(src)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    wheel = next(dist.glob("ctxctrl-*.whl"))
    fresh = tmp_path / "fresh"
    venv.create(fresh, with_pip=False)
    python = fresh / "bin" / "python"
    site = Path(
        subprocess.run(
            [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            check=True,
            capture_output=True,
            text=True,
        ).stdout.strip()
    )
    # reuse this environment's dependencies (torch, numpy, ...) offline; its editable ctxctrl is not seen
    # (.pth files of an added folder are not run), so ctxctrl comes from the wheel alone
    (site / "reuse.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps", "--no-index", str(wheel)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    probe = (
        "import ctxctrl, ctxctrl.model.checkpoint as c; "
        "assert str(c.shipped_checkpoints_dir()).startswith(%r), c.shipped_checkpoints_dir(); "
        "ctrl = ctxctrl.load_controller(plant='evaporator'); print(ctxctrl.__file__, ctrl.meta['stage'])"
    ) % str(site)
    out = subprocess.run([str(python), "-c", probe], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith(str(site / "ctxctrl")), out.stdout
