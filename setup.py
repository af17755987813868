"""Package layout: the repository's top-level folders install under one name, ``shapespace``.

``core/`` -> ``shapespace.core``, ``app/`` -> ``shapespace.app``, and the data folders
``models/`` and ``static/`` -> ``shapespace.models`` / ``shapespace.static``. One unique
top-level name, so the installed code never collides with another project's ``core`` or
``app``; the folders stay where the layout asks for them. Everything else lives in
pyproject.toml; this file only computes the package list and the data files, so that a new
sub-package or a new shipped model needs no edit here.

A shipped model is a folder of ``models/`` with a ``model.json``; each becomes a data-only
package ``shapespace.models.<name>`` (listed explicitly: setuptools warns about folders it
would otherwise treat as implicit packages). ``tests/test_packaging.py`` checks that the wheel
holds every shipped model and the static files.
"""

from pathlib import Path

from setuptools import find_packages, setup

HERE = Path(__file__).resolve().parent
CODE = ("core", "app")
MODEL_FILES = ["*.npz", "*.json"]

packages = [f"shapespace.{p}" for p in find_packages(include=[f"{c}*" for c in CODE])]
package_dir = {f"shapespace.{c}": c for c in CODE}
# data files that code packages carry (the gripper's MJCF beside its module)
package_data = {"shapespace.static": ["*"], "shapespace.core.grasping.physics": ["*.xml"]}
packages.append("shapespace.static")
package_dir["shapespace.static"] = "static"
packages.append("shapespace.models")
package_dir["shapespace.models"] = "models"
for model in sorted((HERE / "models").glob("*/model.json")):
    name = f"shapespace.models.{model.parent.name}"
    packages.append(name)
    package_dir[name] = f"models/{model.parent.name}"
    package_data[name] = MODEL_FILES

setup(packages=packages, package_dir=package_dir, package_data=package_data)
