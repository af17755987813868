"""Surface columns of the evaluation rows: the completed mesh against the case's true mesh
taken into the observation frame by the case's rigid map (checked with a completion that is
the true mesh under the same map: distance 0; and a known offset)."""

from __future__ import annotations

import numpy as np
import pytest
from shapespace.core import space as ss
from shapespace.core.evaluation.experiments import Case, EvalParams
from shapespace.core.evaluation.fits import Fit, TrialContext, _surface_columns
from shapespace.core.space.surface import warp_surface
from shapespace.core.transforms import axis_angle_to_matrix, matrix_to_quaternion


@pytest.fixture(scope="module")
def model():
    from shapespace.core.data.categories import CATEGORIES, instance_params
    from shapespace.core.data.sampling import full_view

    mug = CATEGORIES["mug"]
    meshes = {f"mug_{i:03d}": mug.make_mesh(instance_params("mug", i, 0)) for i in range(3)}
    clouds = {k: full_view(m, n_points=200, subdivisions=1) for k, m in meshes.items()}
    return ss.train(clouds, ss.TrainParams(points=100, canonical="mug_000", workers=1,
                                           max_iterations=20, components=1),
                    name="t", category="mug", progress=False, meshes=meshes)


def _case(R, c, t):
    z = np.zeros((1, 3))
    return Case("inst", "partial_0", "rotation", 0.3, z, z, (), (R, c, t))


def test_surface_columns_follow_the_case_pose(model):
    canon = warp_surface(model, np.zeros(model.q))  # the model's mean mug, canonical frame
    ctx = TrialContext(model, ss.canonical_shape(model), EvalParams(),
                       {"inst": (canon.vertices, canon.faces)})
    R = axis_angle_to_matrix(np.array([0.2, 0.5, 0.1]), 0.7)
    c, t = np.array([0.01, 0.02, 0.05]), np.array([0.1, -0.2, 0.3])
    # the same mesh under the same map: R x + (c + t - R c)
    same = warp_surface(model, np.zeros(model.q), matrix_to_quaternion(R), c + t - R @ c, 1.0)
    cols = _surface_columns(ctx, _case(R, c, t), Fit(np.zeros((1, 3)), (), True, 0.0, "", same))
    assert cols["surface_rms_mm"] == pytest.approx(0.0, abs=1e-6)
    assert cols["surface_folded"] == int(same.folded)
    # shifted 2 mm along the map's z: every distance at most 2 mm, most of the top and
    # bottom faces' exactly
    off = warp_surface(model, np.zeros(model.q), matrix_to_quaternion(R),
                       c + t - R @ c + R @ [0.0, 0.0, 0.002], 1.0)
    cols = _surface_columns(ctx, _case(R, c, t), Fit(np.zeros((1, 3)), (), True, 0.0, "", off))
    assert 0.2 < cols["surface_t2c_rms_mm"] <= 2.0 + 1e-6
    assert cols["surface_c2t_p95_mm"] <= 2.0 + 1e-6


def test_no_columns_without_a_mesh(model):
    ctx = TrialContext(model, ss.canonical_shape(model), EvalParams(), {})
    f = Fit(np.zeros((1, 3)), (), True, 0.0, "", warp_surface(model, np.zeros(model.q)))
    assert _surface_columns(ctx, _case(np.eye(3), np.zeros(3), np.zeros(3)), f) == {}


def test_trial_instances_from_open_meshes_are_repaired_not_refused(tmp_path):
    import trimesh
    from shapespace.core.evaluation.grasp_cases import folder_instances

    box = trimesh.creation.box((0.06, 0.06, 0.1))
    box.apply_translation((0, 0, 0.05))
    box.export(tmp_path / "closed_001.ply")
    top = box.triangles_center[:, 2] > 0.099
    trimesh.Trimesh(box.vertices, box.faces[~top]).export(tmp_path / "open_001.ply")  # no lid
    inst = {i.name: i for i in folder_instances(tmp_path)}
    assert inst["closed_001"].source == "file closed_001.ply"  # accepted as it is: untouched
    assert inst["open_001"].mesh.is_watertight and inst["open_001"].mesh.volume > 0
    assert "voxel remeshed" in inst["open_001"].source
