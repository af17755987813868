"""Tests of the grasp-file IO: versions, conflicts, racing writers and bad content."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
from shapespace.core.data.grasps import (
    Grasp,
    Pose,
    grasps_to_json,
    read_grasp_file,
    write_grasp_file,
)
from shapespace.core.errors import ConflictError, InvalidInputError

from tests._grasp_helpers import sample_grasps

# ---------------------------------------------------------------------------------------------
# grasp files


def test_grasp_file_versions_and_conflict(tmp_path, rng):
    path = tmp_path / "grasps.json"
    assert read_grasp_file(path) == (0, ())
    grasps = sample_grasps(rng)
    assert write_grasp_file(path, grasps, expected_version=0) == 1
    version, back = read_grasp_file(path)
    assert version == 1
    assert grasps_to_json(back) == grasps_to_json(grasps)
    on_disk = json.loads(path.read_text())
    assert on_disk["version"] == 1 and len(on_disk["grasps"]) == 2

    before = path.read_bytes()
    with pytest.raises(ConflictError):
        write_grasp_file(path, grasps[:1], expected_version=0)  # stale
    assert path.read_bytes() == before  # unchanged
    assert write_grasp_file(path, grasps[:1], expected_version=1) == 2
    version, back = read_grasp_file(path)
    assert version == 2 and [g.name for g in back] == ["handle"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grasps.json"]  # no temp/lock files


def test_grasp_file_two_threads_only_one_wins(tmp_path, rng):
    path = tmp_path / "grasps.json"
    write_grasp_file(path, sample_grasps(rng), 0)
    for _ in range(20):
        version, _ = read_grasp_file(path)
        barrier = threading.Barrier(2)
        results: list[object] = []

        def save(name: str, version=version, barrier=barrier, results=results) -> None:
            g = (Grasp(name, (Pose("p", np.zeros(3), np.array([1.0, 0, 0, 0])),)),)
            barrier.wait()
            try:
                results.append(write_grasp_file(path, g, version))
            except ConflictError as exc:
                results.append(exc)

        threads = [threading.Thread(target=save, args=(n,)) for n in ("a", "b")]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        wins = [r for r in results if isinstance(r, int)]
        assert wins == [version + 1]
        assert sum(isinstance(r, ConflictError) for r in results) == 1
        assert read_grasp_file(path)[0] == version + 1


def test_grasp_file_bad_content(tmp_path):
    path = tmp_path / "grasps.json"
    path.write_text("{not json")
    with pytest.raises(InvalidInputError):
        read_grasp_file(path)
    path.write_text(json.dumps({"version": "x", "grasps": []}))
    with pytest.raises(InvalidInputError):
        read_grasp_file(path)
    with pytest.raises(InvalidInputError):
        write_grasp_file(tmp_path / "missing" / "grasps.json", (), 0)
