"""The grasp trials' ``cls-look-again``: the second view a flagged case gets, and the handle it
finds on the view whose mug body hides it (against the instance's own grasp)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from shapespace.core.evaluation.grasp_cases import (
    GraspTrialParams,
    grasp_pose_error,
    make_grasp_cases,
    procedural_instances,
    second_view,
)
from shapespace.core.evaluation.grasp_trials import _cls, _cls_look_again

MODELS = Path(__file__).resolve().parents[3] / "models"


@pytest.fixture(scope="module")
def hidden():
    from shapespace.core.space import load_model

    inst = procedural_instances("mug", 1, start=3)
    p = GraspTrialParams(conditions=(("none", 0.0),))
    (case,) = [c for c in make_grasp_cases(inst, p) if c.view == "partial_1"]
    return load_model(MODELS / "mug"), inst[0], case, p


def test_second_view_is_the_mesh_seen_from_there_in_the_observation_frame(hidden):
    import trimesh

    _, inst, case, p = hidden
    T = case.to_observation
    inv = np.linalg.inv(T)
    toward = np.array([0.0, 0.5, 0.2])
    eye = T[:3, :3] @ (np.asarray(inst.mesh.centroid) + toward) + T[:3, 3]
    cloud, actual = second_view(inst, case, eye, p)
    back = cloud @ inv[:3, :3].T + inv[:3, 3]  # into the mesh's frame
    _, dist, tri = trimesh.proximity.closest_point(inst.mesh, back)
    assert dist.max() < 1e-3  # on the true surface (no noise; voxel centroids: < 1 mm)
    e = inv[:3, :3] @ actual + inv[:3, 3]
    facing = np.einsum("ij,ij->i", inst.mesh.face_normals[tri], e - back)
    assert (facing > 0).mean() > 0.95  # on the side that faces the camera
    d = e - np.asarray(inst.mesh.centroid)
    np.testing.assert_allclose(d / np.linalg.norm(d), toward / np.linalg.norm(toward),
                               atol=1e-9)  # the camera on the asked line of sight


def test_look_again_finds_the_handle_the_body_hides(hidden):
    model, inst, case, p = hidden
    (truth,) = [g for g in inst.grasps if g.name == "handle"]

    def error(pred):
        (g,) = [g for g in pred.grasps if g.name == "handle"]
        return grasp_pose_error(case.to_mesh([g])[0], truth)

    once = _cls(model, case.observed, p.fit, case.viewpoint)[0]
    again = _cls_look_again(model, inst, case, p)
    assert once.ambiguous  # the view hides the handle
    mm, deg = error(again)
    assert mm <= 10.0 and deg <= 15.0, (mm, deg, error(once))
