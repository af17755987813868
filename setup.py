"""Package layout: the repository's top-level folders install under one name, ``shapespace``.

``core/`` -> ``shapespace.core``, ``app/`` -> ``shapespace.app``, and the data folders
``models/`` and ``static/`` -> ``shapespace.models`` / ``shapespace.static``. Everything else
lives in pyproject.toml; this file only computes the sub-package list so that a new
sub-package needs no edit here.
"""

from setuptools import find_packages, setup

CODE = ("core", "app")
DATA = ("models", "static")

packages = [f"shapespace.{p}" for p in find_packages(include=[f"{c}*" for c in CODE])]
packages += [f"shapespace.{d}" for d in DATA]
package_dir = {f"shapespace.{d}": d for d in (*CODE, *DATA)}

setup(packages=packages, package_dir=package_dir)
