"""Packaging beyond pyproject.toml: the shipped checkpoints/ folder becomes the package ``ctxctrl.checkpoints``
(data only), so an installed ``ctxctrl.load_controller()`` finds them; everything else is in pyproject.toml."""

from setuptools import find_packages, setup

setup(
    packages=find_packages(include=["ctxctrl*"]) + ["ctxctrl.checkpoints"],
    package_dir={"ctxctrl.checkpoints": "checkpoints"},
)
