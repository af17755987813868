"""core.data.categories: determinism, canonical frames, grasp geometry, variety, files and CLI."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from shapespace.app.cli import main as cli_main
from shapespace.core.data import categories as C
from shapespace.core.data import sampling as S
from shapespace.core.data.categories import drill, mug
from shapespace.core.data.grasps import grasps_from_json
from shapespace.core.data.io import load_mesh
from shapespace.core.errors import InvalidInputError, NotFoundError
from shapespace.core.transforms import quaternion_to_matrix


def _params(category, seeds=range(1, 6)):
    return [C.instance_params(category, i, 0) for i in seeds]


def _first_hit_distance(mesh, origin, direction):
    loc, _, _ = mesh.ray.intersects_location([origin], [direction], multiple_hits=False)
    assert len(loc) == 1, "ray missed"
    return float(np.linalg.norm(loc[0] - origin))


# ------------------------------------------------------------------ determinism


@pytest.mark.parametrize("category", ["mug", "drill"])
def test_deterministic_for_a_seed(category):
    module = C.CATEGORIES[category]
    a = C.instance_params(category, 3, 7)
    b = C.instance_params(category, 3, 7)
    assert a == b and a != C.instance_params(category, 3, 8)
    np.testing.assert_array_equal(module.make_mesh(a).vertices, module.make_mesh(b).vertices)
    assert C.instance_params(category, 0, 123) == module.canonical_params()


def test_generate_files_are_reproducible(tmp_path):
    a = C.generate("mug", 3, 5, tmp_path / "a")
    C.generate("mug", 4, 5, tmp_path / "b")  # instance i does not depend on count
    assert [p.name for p in a] == ["mug_000.ply", "mug_001.ply", "mug_002.ply"]
    for p in a:
        for suffix in (".ply", ".grasps.json", ".params.json"):
            name = p.name.replace(".ply", suffix)
            assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()


def test_generated_files_round_trip(tmp_path):
    paths = C.generate("drill", 2, 1, tmp_path)
    for i, path in enumerate(paths):
        mesh = load_mesh(path)
        meta = json.loads(path.with_name(path.stem + ".params.json").read_text())
        assert meta["category"] == "drill" and meta["index"] == i and meta["seed"] == 1
        params = C.params_from_json("drill", meta["params"])
        assert params == C.instance_params("drill", i, 1)
        np.testing.assert_allclose(mesh.vertices, drill.make_mesh(params).vertices, atol=1e-12)
        doc = json.loads(path.with_name(path.stem + ".grasps.json").read_text())
        assert doc["version"] == 1
        grasps = grasps_from_json(doc)
        ref = drill.ground_truth_grasps(params)
        assert [g.name for g in grasps] == ["handle"]
        np.testing.assert_allclose(grasps[0].poses[1].position, ref[0].poses[1].position)


def test_cli_generate(tmp_path, capsys):
    assert cli_main(["generate", "mug", "--count", "2", "--seed", "3", "--out",
                     str(tmp_path), "--quiet"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "mug_000.grasps.json", "mug_000.params.json", "mug_000.ply",
        "mug_001.grasps.json", "mug_001.params.json", "mug_001.ply"]
    assert "wrote 2 mug meshes" in capsys.readouterr().out
    assert cli_main(["generate", "mug", "--count", "0", "--out", str(tmp_path)]) == 2


def test_cli_generate_views_are_partial_views_of_the_mesh(tmp_path, capsys):
    from shapespace.core.data.io import load_mesh, read_cloud

    out = tmp_path / "set"
    assert cli_main(["generate", "mug", "--count", "1", "--seed", "3", "--start", "1",
                     "--views", "2", "--noise", "0", "--out", str(out), "--quiet"]) == 0
    assert "wrote 2 partial views" in capsys.readouterr().out
    views = sorted((out / "views").iterdir())
    assert [p.name for p in views] == ["mug_001_view0.ply", "mug_001_view1.ply"]
    mesh = load_mesh(out / "mug_001.ply")
    clouds = [read_cloud(p) for p in views]
    for cloud in clouds:
        # noiseless: every point is on the mesh surface; a single view: only part of it
        _, dist, _ = mesh.nearest.on_surface(cloud[::10])
        assert dist.max() < 1e-6 and len(cloud) > 100
        assert np.ptp(cloud, axis=0).min() < np.ptp(mesh.vertices, axis=0).max()
    assert not np.allclose(clouds[0].mean(0), clouds[1].mean(0), atol=1e-3)  # different sides
    # the views stay out of the instance folder that train/evaluate read
    assert sorted(p.name for p in out.iterdir() if p.is_file())[0] == "mug_001.grasps.json"
    assert cli_main(["generate", "mug", "--views", "-1", "--out", str(out)]) == 2


def test_bad_requests():
    with pytest.raises(NotFoundError):
        C.generate("teapot", 1, 0, "/tmp/never")
    with pytest.raises(InvalidInputError):
        C.generate("mug", 0, 0, "/tmp/never")
    with pytest.raises(InvalidInputError):
        mug.make_mesh(dataclasses.replace(mug.canonical_params(), handle_shape="star"))
    with pytest.raises(InvalidInputError):
        mug.make_mesh(dataclasses.replace(mug.canonical_params(), height=float("nan")))
    with pytest.raises(InvalidInputError):
        drill.make_mesh(dataclasses.replace(drill.canonical_params(), chuck_radius=0.1))
    with pytest.raises(InvalidInputError):
        C.params_from_json("mug", {"radius": 0.04, "colour": 1.0})


# ------------------------------------------------------------------ frames


@pytest.mark.parametrize("params", [mug.canonical_params(), *_params("mug")])
def test_mug_frame(params):
    m = mug.make_mesh(params)
    v = m.vertices
    assert v[:, 2].min() == pytest.approx(0.0, abs=1e-12)
    assert v[:, 2].max() == pytest.approx(params.height, abs=1e-9)
    # body axis through the origin: symmetric in y and at -x (the side without handle)
    assert -v[:, 0].min() == pytest.approx(max(params.radius_bottom, params.radius_top), abs=1e-6)
    assert v[:, 1].max() == pytest.approx(-v[:, 1].min(), abs=1e-9)
    # handle towards +x
    r_max = max(params.radius_bottom, params.radius_top)
    assert v[:, 0].max() > r_max + params.handle_reach
    # opening at +z: a ray straight down the axis first hits the floor inside
    d = _first_hit_distance(m, [0.0, 0.0, params.height + 0.1], [0.0, 0.0, -1.0])
    assert d == pytest.approx(params.height + 0.1 - params.bottom, abs=1e-6)
    assert 0.035 <= params.radius <= 0.055 and 0.07 <= params.height <= 0.12


@pytest.mark.parametrize("params", [drill.canonical_params(), *_params("drill")])
def test_drill_frame(params):
    m = drill.make_mesh(params)
    v = m.vertices
    assert v[:, 2].min() == pytest.approx(0.0, abs=1e-12)
    # the chuck points towards +y: the foremost vertices lie on the motor axis
    front = v[v[:, 1] > v[:, 1].max() - 1e-3]
    assert np.all(np.abs(front[:, 2] - params.motor_z) < params.chuck_radius)
    assert np.all(np.abs(front[:, 0]) < params.chuck_radius)
    # handle axis near the z axis through the origin: the handle's cross-section at mid
    # height is centred on the tilted axis (measured with rays from +-x and +-y)
    z = 0.5 * (params.grip_bottom_z + params.trigger_z)
    c = params.axis_point(z)
    assert np.linalg.norm(c[:2]) < 0.05
    dx = [_first_hit_distance(m, c + [s * 0.3, 0, 0], [-s, 0, 0]) for s in (1, -1)]
    assert dx[0] == pytest.approx(dx[1], abs=1e-6)
    assert 0.3 - dx[0] == pytest.approx(0.5 * params.handle_width, abs=2e-4)
    ext = v.max(0) - v.min(0)
    assert 0.18 < ext.max() < 0.32


def _drill_samples(n=20):
    return [drill.canonical_params(), *[drill.sample_params(np.random.default_rng([77, i]))
                                        for i in range(n)]]


@pytest.mark.parametrize("params", _drill_samples())
def test_drill_is_shaped_like_a_cordless_drill_as_sold(params):
    """Sizes of drill/drivers on sale (compact to full size: 15–28 cm long, 20–28 cm high,
    7–10 cm wide battery packs), measured on the mesh with rays, not read from the params:
    a battery pack wider and longer than the grip, the chuck at the front on the housing's
    axis, the trigger at the top front of the grip."""
    m = drill.make_mesh(params)
    ext = m.extents
    assert 0.15 <= ext[1] <= 0.29 and 0.20 <= ext[2] <= 0.28 and ext[0] <= 0.10 + 1e-9
    far = 0.5

    def across(point, direction):
        point = np.asarray(point, dtype=float)
        d = np.asarray(direction, dtype=float)
        return 2 * far - sum(_first_hit_distance(m, point + s * far * d, -s * d) for s in (1, -1))

    # battery: measured across x and along y at half its height
    yb = params.axis_point(params.battery_height)[1] + params.battery_offset
    mid = [0.0, yb, 0.5 * params.battery_height]
    battery_w, battery_l = across(mid, [1, 0, 0]), across(mid, [0, 1, 0])
    assert 0.07 - 1e-6 <= battery_w <= 0.10 + 1e-6 and battery_l >= 0.095 - 1e-6
    # the grip, across x and front to back (horizontally) at its middle
    zg = 0.5 * (params.grip_bottom_z + params.housing_bottom_z)
    grip_w = across(params.axis_point(zg), [1, 0, 0])
    grip_d = across(params.axis_point(zg), [0, 1, 0])
    assert battery_w > grip_w + 0.025 and battery_l > grip_d + 0.03
    assert 0.030 - 1e-4 <= grip_w <= 0.040 + 1e-4
    # the housing sits on the grip: the grip's top is covered by it (a ray down from above the
    # drill at the grip axis first meets the housing's top, a body height above its underside)
    top = params.axis_point(params.housing_bottom_z)
    drop = _first_hit_distance(m, [0.0, top[1], 1.0], [0.0, 0.0, -1.0])
    assert 1.0 - drop == pytest.approx(params.housing_bottom_z + params.body_height, abs=2e-3)
    # the chuck: the front 1 cm is a solid of revolution about the housing's axis, 3–4.6 cm
    # across, and the drill's front end
    y_tip = m.vertices[:, 1].max()
    tip = [0.0, y_tip - 0.01, params.motor_z]
    assert across(tip, [1, 0, 0]) == pytest.approx(across(tip, [0, 0, 1]), abs=1e-3)
    assert 0.5 * 0.030 <= params.chuck_radius and 2 * params.chuck_radius <= 0.046
    assert y_tip > params.axis_point(params.motor_z)[1] + 0.09
    # the trigger: at the top front of the grip, in its upper quarter, below the housing
    span = params.housing_bottom_z - params.grip_bottom_z
    assert params.trigger_z > params.grip_bottom_z + 0.75 * span
    assert params.trigger_z + 0.5 * params.trigger_length < params.housing_bottom_z
    assert 0.0 <= params.handle_tilt <= 20.0


def test_every_drill_is_one_closed_solid_that_stands_on_its_battery():
    """Like a drill put down on a bench: the centre of mass (uniform density, of the parts
    unioned into one solid) lies over the battery's footprint, at least 1 cm inside it."""
    from shapespace.core.data.repair import repair_mesh

    for params in _drill_samples(30):
        solid = repair_mesh(drill.make_mesh(params))
        assert solid.mesh.is_watertight and solid.mesh.volume > 0, solid.notes
        assert len(solid.mesh.split(only_watertight=False)) == 1
        com = solid.mesh.center_mass
        yb = params.axis_point(params.battery_height)[1] + params.battery_offset
        assert abs(com[1] - yb) < 0.5 * params.battery_length - 0.01
        assert abs(com[0]) < 1e-6


# ------------------------------------------------------------------ grasps


def _grasp_checks(mesh, grasp, approach_expected=None):
    pre, g = grasp.poses
    assert [pre.name, g.name] == ["pre-grasp", "grasp"]
    rot = quaternion_to_matrix(g.quaternion)
    closing, approach = rot[:, 0], rot[:, 2]
    if approach_expected is not None:
        np.testing.assert_allclose(approach, approach_expected, atol=1e-9)
    # the opening equals the part width measured along the closing direction
    width = sum(_first_hit_distance(mesh, g.position, s * closing) for s in (1, -1))
    assert width == pytest.approx(g.params["opening"], rel=0.03, abs=2e-4)
    assert pre.params["opening"] > g.params["opening"]
    # the grasp point is within the part, near its surface; the pre-grasp is clear of it
    _, dist, _ = mesh.nearest.on_surface([g.position, pre.position])
    assert dist[0] <= 0.5 * g.params["opening"] + 1e-3
    assert dist[1] > 0.03
    np.testing.assert_allclose(pre.position, g.position - 0.08 * approach, atol=1e-12)


@pytest.mark.parametrize("params", [mug.canonical_params(), *_params("mug")])
def test_mug_grasps(params):
    m = mug.make_mesh(params)
    handle, rim = mug.ground_truth_grasps(params)
    assert (handle.name, rim.name) == ("handle", "rim")
    _grasp_checks(m, handle, [-1.0, 0.0, 0.0])
    _grasp_checks(m, rim, [0.0, 0.0, -1.0])
    assert handle.poses[1].params["opening"] == pytest.approx(params.handle_width)
    # the handle grasp is the outermost point of the handle's centreline (same semantic point
    # on every instance): the outer surface lies half a tube thickness beyond it along +x
    p = handle.poses[1].position
    assert m.vertices[:, 0].max() == pytest.approx(p[0] + 0.5 * params.handle_thickness, abs=5e-4)


@pytest.mark.parametrize("params", [drill.canonical_params(), *_params("drill")])
def test_drill_grasp_at_trigger(params):
    m = drill.make_mesh(params)
    (handle,) = drill.ground_truth_grasps(params)
    _grasp_checks(m, handle, params.forward)
    # the trigger is straight ahead of the grasp, just beyond the handle's front face
    ahead = _first_hit_distance(m, handle.poses[1].position + 0.2 * params.forward,
                                -params.forward)
    assert 0.2 - ahead == pytest.approx(0.5 * params.handle_depth + params.trigger_depth,
                                        abs=1e-3)


# ------------------------------------------------------------------ variety


@pytest.mark.parametrize("category", ["mug", "drill"])
def test_instances_vary_in_several_independent_parameters(category):
    module = C.CATEGORIES[category]
    ps = [module.sample_params(np.random.default_rng(i)) for i in range(300)]
    ranges = module.RANGES
    table = np.array([[getattr(p, k) for k in ranges] for p in ps])
    lo, hi = np.array([r[0] for r in ranges.values()]), np.array([r[1] for r in ranges.values()])
    spread = table.std(axis=0) / (hi - lo)
    assert np.sum(spread > 0.15) >= 8  # most parameters vary across their range
    corr = np.corrcoef(table.T)
    off = np.abs(corr[~np.eye(len(ranges), dtype=bool)])
    assert np.median(off) < 0.1  # independent modes, not one size knob
    if category == "mug":
        assert {p.handle_shape for p in ps} == set(mug.HANDLE_SHAPES)
    # the meshes differ in overall size too
    ext = np.array([module.make_mesh(p).extents for p in ps[:8]])
    assert np.all(ext.std(axis=0) > 0.002)


def test_full_view_of_mug_sees_inside():
    p = mug.canonical_params()
    pts = S.full_view(mug.make_mesh(p), n_points=2000)
    r = np.linalg.norm(pts[:, :2], axis=1)
    mid = (pts[:, 2] > 0.3 * p.height) & (pts[:, 2] < 0.7 * p.height)
    inner = mid & (np.abs(r - (p.radius - p.wall)) < 1.5e-3)
    assert inner.sum() > 50
    assert np.sum((pts[:, 2] < p.bottom + 1e-3) & (pts[:, 2] > p.bottom - 1e-3) & (r < 0.02)) > 10


def test_generate_start_leaves_out_canonical(tmp_path):
    paths = C.generate("mug", 2, 9, tmp_path, start=1)
    assert [p.name for p in paths] == ["mug_001.ply", "mug_002.ply"]
    meta = json.loads((tmp_path / "mug_001.params.json").read_text())
    assert C.params_from_json("mug", meta["params"]) == C.instance_params("mug", 1, 9)
    with pytest.raises(InvalidInputError):
        C.generate("mug", 5, 9, tmp_path, start=998)
