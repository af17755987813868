"""Shared fixtures. ``SHARED`` is ``../shared`` (real meshes, CPD pairs) when it exists."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
ARTIFACTS = ROOT / "artifacts"


def shared_path(*parts: str) -> Path:
    """A path under ../shared, skipping the test when it is absent."""
    p = SHARED.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"{p} not available")
    return p


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def trained_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A models folder holding the tiny ``blob`` model, trained once per session. Read only:
    tests that write (grasps, new models) work on a copy."""
    from tests._service_models import train_blob

    root = tmp_path_factory.mktemp("blob-models")
    train_blob(root)
    return root


@pytest.fixture
def models_dir(trained_dir: Path, tmp_path: Path) -> Path:
    """A writable copy of ``trained_dir`` for one test."""
    from tests._service_models import copy_models

    return copy_models(trained_dir, tmp_path)


@pytest.fixture
def svc(models_dir: Path):
    """A real :class:`Service` over ``models_dir``, closed after the test."""
    from shapespace.app.service import Service

    s = Service(models_dir, fit_timeout_s=60, queue_timeout_s=30)
    yield s
    s.close()


@pytest.fixture(scope="session")
def live_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A ROS 2 bag of ``LIVE_FRAMES`` rendered frames of the held-out mug, the camera moving
    on a tf tree (``tests/_robot_bags.py``, topics ``TOPICS``), written once per session.
    Read only."""
    from _robot_bags import LIVE_FRAMES, scene, write_ros2_bag

    return write_ros2_bag(tmp_path_factory.mktemp("live-bag") / "bag", scene(LIVE_FRAMES))


@pytest.fixture(scope="session")
def live_track(live_bag: Path):
    """``shapespace track``'s run of the shipped mug model on every frame of ``live_bag``
    (``keep=True``: the results in the summary), once per session."""
    from _robot_bags import TOPICS
    from shapespace.core.robot import read_frames, track
    from shapespace.core.space.store import SHIPPED_MODELS_DIR

    return track(SHIPPED_MODELS_DIR / "mug", read_frames(live_bag, TOPICS), "base_link",
                 keep=True)
