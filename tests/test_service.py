"""app/service.py: model registry, shapes, grasps, completion workers, training jobs.

The reference numbers come from the model's stored arrays through METHOD.md's closed forms
(deformed shape C + B0 + Σ x_k B_k; the field v(p) = Σ_m g(c_m, p) W_m), and from known rigid
transforms applied to exact model shapes, never from the service's own earlier output.
"""

from __future__ import annotations

import json
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from shapespace.app.service import (
    FitTimeoutError,
    PayloadTooLargeError,
    Service,
    ServiceBusyError,
    TrainingOptions,
)
from shapespace.core.errors import (
    ConflictError,
    InvalidInputError,
    NotFoundError,
    UnsupportedFormatError,
)
from shapespace.core.transforms import matrix_to_quaternion, quaternion_to_matrix

from tests._service_models import blob_meshes, mesh_bytes, rotation_z

GRASPS = [
    {
        "name": "side",
        "poses": [
            {"name": "pre", "position": [0.09, 0.0, 0.06], "quaternion": [1, 0, 0, 0]},
            {
                "name": "grasp",
                "position": [0.06, 0.0, 0.06],
                "quaternion": [0.0, 0.0, 0.7071067811865476, 0.7071067811865476],
                "params": {"opening": 0.08},
            },
        ],
    }
]


@pytest.fixture
def models_dir(trained_dir: Path, tmp_path: Path) -> Path:
    """A private copy (tests write grasps and new models) plus two broken folders."""
    d = tmp_path / "models"
    shutil.copytree(trained_dir, d)
    (d / "broken").mkdir()
    (d / "broken" / "model.json").write_text("{not json")
    (d / "Bad.Name").mkdir()
    return d


@pytest.fixture
def svc(models_dir: Path):
    s = Service(models_dir, fit_timeout_s=60, queue_timeout_s=30)
    yield s
    s.close()


@pytest.fixture(scope="module")
def ro_svc(trained_dir: Path):
    """One service (and its warm fit workers) for the tests that only read and fit."""
    s = Service(trained_dir, fit_timeout_s=60, queue_timeout_s=30)
    yield s
    s.close()


def arrays(models_dir: Path, name: str = "blob") -> dict[str, np.ndarray]:
    with np.load(models_dir / name / "arrays.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def card(models_dir: Path, name: str = "blob") -> dict:
    return json.loads((models_dir / name / "model.json").read_text())


def reference_weights(a: dict[str, np.ndarray], x: np.ndarray) -> np.ndarray:
    """W(x) = reshape(μ + s ⊙ (L x)) (normalised frame), METHOD.md §2."""
    return a["weights_mean"] + a["weights_std"] * np.tensordot(x, a["components"], axes=1)


def reference_field(a: dict[str, np.ndarray], beta: float, x: np.ndarray, p_m: np.ndarray):
    """p + v(p) in metres for query points ``p_m`` (K, 3), from the stored arrays."""
    c, s = a["center"], float(a["scale"])
    p = (p_m - c) / s
    d2 = ((p[:, None, :] - a["canonical"][None]) ** 2).sum(-1)
    g = np.exp(-d2 / (2 * beta**2))
    return c + s * (p + g @ reference_weights(a, x))


# ----------------------------------------------------------------------------- registry


def test_loads_good_models_and_skips_broken_ones(svc: Service, models_dir: Path) -> None:
    listed = svc.list_models()
    assert [m["name"] for m in listed] == ["blob"]
    a = arrays(models_dir)
    assert listed[0] == {
        "name": "blob",
        "category": "blob",
        "instances": 5,
        "q": a["components"].shape[0],
        "points": a["canonical"].shape[0],
    }


def test_model_info_matches_the_stored_arrays(svc: Service, models_dir: Path) -> None:
    info = svc.model_info("blob")
    a, c = arrays(models_dir), card(models_dir)
    assert info["instances"] == c["instances"]
    np.testing.assert_allclose(info["latent_std"], a["latent_std"])
    np.testing.assert_allclose(info["explained_variance"], a["explained_variance"])
    for i, inst in enumerate(c["instances"]):
        np.testing.assert_allclose(info["training_latents"][inst], a["training_latents"][i])
    assert info["card"]["name"] == "blob"
    json.dumps(info, allow_nan=False)  # JSON-ready


@pytest.mark.parametrize("bad", ["nope", "../blob", "blob/../blob", "", "BLOB", None, 3])
def test_unknown_or_invalid_names_are_not_found(svc: Service, bad) -> None:
    with pytest.raises(NotFoundError):
        svc.model_info(bad)


def test_canonical_is_the_stored_canonical_in_metres(svc: Service, models_dir: Path) -> None:
    a = arrays(models_dir)
    out = svc.canonical("blob")
    np.testing.assert_allclose(out["points"], a["center"] + a["scale"] * a["canonical"], atol=1e-12)


def test_shape_matches_the_closed_form(svc: Service, models_dir: Path) -> None:
    a = arrays(models_dir)
    beta = card(models_dir)["parameters"]["beta"]
    q = a["components"].shape[0]
    x = np.linspace(-1.0, 1.0, q) * a["latent_std"]
    out = svc.shape("blob", x.tolist())
    # a canonical point deforms to c + v(c): the field evaluated at the canonical itself
    expected = reference_field(a, beta, x, a["center"] + a["scale"] * a["canonical"])
    np.testing.assert_allclose(out["points"], expected, atol=1e-9)
    assert out["grasps"] == []  # no grasps saved yet


@pytest.mark.parametrize(
    "make",
    [
        lambda q: [0.0] * (q + 1),
        lambda q: [True] + [0.0] * (q - 1),
        lambda q: [float("nan")] * q,
        lambda q: [1e9] * q,
        lambda q: "zero",
        lambda q: None,
        lambda q: [[0.0] * q],
    ],
)
def test_shape_rejects_bad_latents(svc: Service, make) -> None:
    q = svc.model_info("blob")["q"]
    with pytest.raises(InvalidInputError):
        svc.shape("blob", make(q))


def test_interpolate_between_instances(svc: Service, models_dir: Path) -> None:
    a = arrays(models_dir)
    la, lb = a["training_latents"][1], a["training_latents"][3]
    for alpha in (0.0, 0.25, 1.0, 1.5):
        out = svc.interpolate("blob", "blob_001", "blob_003", alpha)
        np.testing.assert_allclose(out["latent"], (1 - alpha) * la + alpha * lb, atol=1e-12)
    mixed = svc.interpolate("blob", "blob_001", lb.tolist(), 0.5)
    np.testing.assert_allclose(mixed["latent"], 0.5 * (la + lb), atol=1e-12)
    with pytest.raises(NotFoundError):
        svc.interpolate("blob", "blob_001", "blob_999", 0.5)
    for bad in (True, float("inf"), "half", 1e9):
        with pytest.raises(InvalidInputError):
            svc.interpolate("blob", "blob_001", "blob_003", bad)


# ----------------------------------------------------------------------------- grasps


def test_grasps_versioned_atomic_and_conflicting(svc: Service, models_dir: Path) -> None:
    events: list[tuple[str, str]] = []
    unsubscribe = svc.add_listener(lambda e, n: events.append((e, n)))
    version, grasps = svc.get_grasps("blob")
    assert grasps == []
    new = svc.put_grasps("blob", GRASPS, version)
    assert new == version + 1
    assert events == [("grasps", "blob")]
    on_disk = json.loads((models_dir / "blob" / "grasps.json").read_text())
    assert on_disk["version"] == new and on_disk["grasps"][0]["name"] == "side"

    with pytest.raises(ConflictError):  # stale: based on the old version
        svc.put_grasps("blob", [], version)
    with pytest.raises(InvalidInputError):  # malformed: a pose without a position
        svc.put_grasps("blob", [{"name": "x", "poses": [{"name": "p"}]}], new)
    with pytest.raises(InvalidInputError):
        svc.put_grasps("blob", GRASPS, True)
    assert svc.get_grasps("blob")[0] == new
    assert json.loads((models_dir / "blob" / "grasps.json").read_text()) == on_disk

    # persisted: a new service over the same folder sees the saved version
    other = Service(models_dir)
    try:
        v2, g2 = other.get_grasps("blob")
        assert v2 == new and g2[0]["poses"][1]["params"] == {"opening": 0.08}
    finally:
        other.close()
    unsubscribe()
    svc.put_grasps("blob", [], new)
    assert len(events) == 1


def test_concurrent_saves_with_one_version_have_one_winner(svc: Service) -> None:
    version, _ = svc.get_grasps("blob")
    results: list[str] = []

    def save() -> None:
        try:
            svc.put_grasps("blob", GRASPS, version)
            results.append("ok")
        except ConflictError:
            results.append("conflict")

    threads = [threading.Thread(target=save) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(results) == ["conflict"] * 5 + ["ok"]
    assert svc.get_grasps("blob")[0] == version + 1


def test_warp_matches_the_field_and_rigid_transform(svc: Service, models_dir: Path) -> None:
    a = arrays(models_dir)
    beta = card(models_dir)["parameters"]["beta"]
    q = a["components"].shape[0]
    x = 0.7 * a["latent_std"] * np.cos(np.arange(q))
    R = rotation_z(40.0)
    t, s = np.array([0.3, -0.1, 0.05]), 1.2
    poses = GRASPS[0]["poses"]
    out = svc.warp(
        "blob",
        x.tolist(),
        poses,
        rotation=matrix_to_quaternion(R).tolist(),
        translation=t.tolist(),
        scale=s,
        carry="field",
    )
    p = np.array([pp["position"] for pp in poses])
    expected = s * reference_field(a, beta, x, p) @ R.T + t
    np.testing.assert_allclose([o["position"] for o in out], expected, atol=1e-9)
    for o in out:  # unit quaternions
        assert abs(np.linalg.norm(o["quaternion"]) - 1) < 1e-9
    # a pose at a canonical point lands on that point of the deformed shape
    c0 = (a["center"] + a["scale"] * a["canonical"][7]).tolist()
    (o,) = svc.warp("blob", x.tolist(), [{"name": "p", "position": c0}])
    np.testing.assert_allclose(o["position"], svc.shape("blob", x.tolist())["points"][7], atol=1e-9)
    # zero rotation of the frame at zero latent: orientation only changes by the field's Jacobian
    for bad in (
        dict(scale=0.0),
        dict(scale=True),
        dict(rotation=[0, 0, 0, 0]),
        dict(translation=[0, 0]),
    ):
        with pytest.raises(InvalidInputError):
            svc.warp("blob", x.tolist(), poses, **bad)
    with pytest.raises(InvalidInputError):
        svc.warp("blob", x.tolist(), [])


# ----------------------------------------------------------------------------- completion


def exact_observation(svc: Service, x: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    shape = np.asarray(svc.shape("blob", x.tolist())["points"])
    return shape @ R.T + t


def test_complete_recovers_a_known_transform(svc: Service, models_dir: Path) -> None:
    a = arrays(models_dir)
    svc.put_grasps("blob", GRASPS, svc.get_grasps("blob")[0])
    x = a["training_latents"][2]
    R, t = rotation_z(25.0), np.array([0.4, -0.2, 0.1])
    obs = exact_observation(svc, x, R, t)
    out = svc.complete("blob", obs, {"starts": 8, "estimate_scale": False})
    expected_keys = {
        "model",
        "latent",
        "rotation",
        "translation",
        "scale",
        "energy",
        "sigma2",
        "fit_quality",
        "iterations",
        "seconds",
        "start",
        "notes",
        "ambiguous",
        "energy_gap",
        "grasps",
        "points",
        "observed_points",
        "wait_seconds",
    }
    assert set(out) == expected_keys
    json.dumps(out, allow_nan=False)
    Rf = quaternion_to_matrix(np.asarray(out["rotation"]))
    # the blob is nearly symmetric, so compare the mapped shapes rather than the parameters
    completed = np.asarray(out["points"])
    assert completed.shape == (a["canonical"].shape[0], 3)
    assert np.sqrt(np.mean(np.sum((completed - obs) ** 2, axis=1))) < 2e-3
    assert out["fit_quality"] > 0.9
    assert out["observed_points"] == len(obs)
    # the grasps are warped with the fit's own latent and transform
    warped = svc.warp(
        "blob",
        out["latent"],
        GRASPS[0]["poses"],
        rotation=out["rotation"],
        translation=out["translation"],
        scale=out["scale"],
    )
    np.testing.assert_allclose(
        [p["position"] for p in out["grasps"][0]["poses"]],
        [p["position"] for p in warped],
        atol=1e-9,
    )
    assert np.allclose(Rf @ Rf.T, np.eye(3), atol=1e-9)


@pytest.mark.parametrize(
    "points",
    [
        np.zeros((5, 3)),  # too few
        np.full((50, 3), np.nan),
        np.ones((50, 2)),
        np.ones((50, 3)),  # all coincide
        [[True, 0, 0]] * 20,
        [[0, 0, "1"]] * 20,
        "points",
    ],
)
def test_complete_rejects_unusable_clouds(ro_svc: Service, points) -> None:
    with pytest.raises(InvalidInputError):
        ro_svc.complete("blob", points)


def test_complete_rejects_bad_options(ro_svc: Service) -> None:
    svc = ro_svc
    obs = np.random.default_rng(0).normal(size=(50, 3)) * 0.05
    for bad in (
        {"starts": 0},
        {"starts": True},
        {"starts": 2.5},
        {"energy": "x"},
        {"estimate_scale": 1},
        {"retry": "no"},
        {"occlusion": "yes"},
        {"viewpoint": [0.0, 0.0]},
        {"viewpoint": [0.0, float("nan"), 0.0]},
        {"viewpoint": "origin"},
        {"bogus": 1},
    ):
        with pytest.raises(InvalidInputError):
            svc.complete("blob", obs, bad)


def test_retry_option_maps_to_the_inference_parameter() -> None:
    from dataclasses import replace

    from shapespace.app.service import CompleteOptions
    from shapespace.core.inference import InferenceParams

    assert CompleteOptions(retry=False).validated().as_params() == {"retry_quality": None}
    assert CompleteOptions(retry=True).validated().as_params() == {}
    assert CompleteOptions(starts=4).as_params() == {"starts": 4}
    # the overrides are real InferenceParams fields (the fit worker applies them by name)
    params = replace(InferenceParams(), **CompleteOptions(retry=False).as_params())
    assert params.retry_quality is None
    opts = CompleteOptions(occlusion=False, viewpoint=[1, 2, 3]).validated()
    params = replace(InferenceParams(), **opts.as_params())
    assert params.occlusion is False and params.viewpoint == (1.0, 2.0, 3.0)


@pytest.mark.parametrize("fmt", ["ply", "pcd", "xyz", "npy"])
def test_complete_bytes_reads_every_format(ro_svc: Service, trained_dir: Path, fmt: str) -> None:
    from shapespace.core.io import cloud_to_bytes

    svc, models_dir = ro_svc, trained_dir
    a = arrays(models_dir)
    obs = exact_observation(svc, a["training_latents"][1], rotation_z(-15.0), np.array([0, 0.1, 0]))
    data = cloud_to_bytes(obs, fmt)
    by_name = svc.complete_bytes("blob", data, f"scan.{fmt}", None, {"starts": 4})
    by_content = (
        svc.complete_bytes("blob", data, None, None, {"starts": 4}) if fmt != "xyz" else None
    )
    for out in filter(None, (by_name, by_content)):
        assert out["observed_points"] == len(obs)
        assert out["fit_quality"] > 0.9


def test_complete_bytes_errors(models_dir: Path) -> None:
    with Service(models_dir, max_upload_bytes=1000) as svc:
        with pytest.raises(UnsupportedFormatError):
            svc.complete_bytes("blob", b"ply\n", "scan.stp")
        with pytest.raises(UnsupportedFormatError):
            svc.complete_bytes("blob", b"1 2 3\n", None, "docx")
        with pytest.raises(InvalidInputError):
            svc.complete_bytes("blob", b"ply\nformat ascii 1.0\nelement vertex 99\nend_header\n1 2")
        with pytest.raises(InvalidInputError):
            svc.complete_bytes("blob", b"")
        with pytest.raises(PayloadTooLargeError):
            svc.complete_bytes("blob", b"0 0 0\n" * 200, "a.xyz")
        with pytest.raises(NotFoundError):
            svc.complete_bytes("nope", b"0 0 0\n", "a.xyz")


def slow_cloud() -> np.ndarray:
    rng = np.random.default_rng(1)
    return rng.normal(size=(20000, 3)) * np.array([0.05, 0.04, 0.06])


# a legitimately long fit (a few seconds here): 64 yaw angles x 6 tilts of starting rotations
SLOW = {"starts": 64, "max_iterations": 1000, "rotations": "full"}


def test_fit_time_limit_kills_the_worker_and_recovers(models_dir: Path) -> None:
    with Service(models_dir, max_concurrent_fits=1, fit_timeout_s=0.3) as svc:
        svc.warm_up()
        worker = svc._workers[0]
        pid = worker.pid
        assert pid is not None
        t0 = time.perf_counter()
        with pytest.raises(FitTimeoutError):
            svc.complete("blob", slow_cloud(), SLOW)
        assert time.perf_counter() - t0 < 10
        assert worker.pid is None  # killed
        svc.fit_timeout_s = 60
        obs = exact_observation(svc, np.zeros(svc.model_info("blob")["q"]), np.eye(3), np.zeros(3))
        assert svc.complete("blob", obs, {"starts": 2})["fit_quality"] > 0.9  # a new worker


def test_busy_workers_give_a_clear_error(models_dir: Path) -> None:
    with Service(models_dir, max_concurrent_fits=1, queue_timeout_s=0.2, fit_timeout_s=60) as svc:
        svc.warm_up()
        started = threading.Event()
        result: list[object] = []

        def slow() -> None:
            started.set()
            try:
                result.append(svc.complete("blob", slow_cloud(), SLOW))
            except Exception as exc:  # noqa: BLE001 - recorded for the assert
                result.append(exc)

        th = threading.Thread(target=slow)
        th.start()
        started.wait()
        time.sleep(0.3)
        assert svc.busy()["running_fits"] == 1
        with pytest.raises(ServiceBusyError):
            svc.complete("blob", slow_cloud(), {"starts": 1})
        th.join(60)
        assert isinstance(result[0], dict)


# ----------------------------------------------------------------------------- training


def wait_job(svc: Service, job_id: str, timeout: float = 120.0) -> dict:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        j = svc.job(job_id)
        if j["state"] in ("done", "failed"):
            return j
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} did not finish: {svc.job(job_id)}")


def test_training_job_end_to_end(svc: Service, models_dir: Path) -> None:
    events: list[tuple[str, str]] = []
    svc.add_listener(lambda e, n: events.append((e, n)))
    meshes = blob_meshes(2)
    files = [(f"../../{k}.ply", mesh_bytes(m)) for k, m in list(meshes.items())[:4]]
    files[1] = ("/etc/passwd.stl", mesh_bytes(meshes["blob_001"], "stl"))
    job_id = svc.start_training(
        "blob2", "blob", files, TrainingOptions(points=50, canonical="blob_000", max_iterations=30)
    )
    j = wait_job(svc, job_id)
    assert j["state"] == "done", j
    assert j["progress"] == 1.0
    assert j["result"]["model"] == "blob2"
    names = [m["name"] for m in svc.list_models()]
    assert names == ["blob", "blob2"]
    info = svc.model_info("blob2")
    assert info["instances"] == ["blob_000", "blob_002", "blob_003", "passwd"]
    assert (models_dir / "blob2" / "arrays.npz").is_file()
    assert ("model_added", "blob2") in events
    assert not any(svc.jobs_dir.iterdir())  # staged uploads removed
    # the new model works and is loaded by a fresh service too
    with Service(models_dir) as other:
        assert other.model_info("blob2")["q"] == info["q"]
    with pytest.raises(ConflictError):
        svc.start_training("blob2", "blob", files, {"points": 50})


def test_training_rejects_bad_requests(svc: Service) -> None:
    m = mesh_bytes(blob_meshes(1)["blob_000"])
    with pytest.raises(InvalidInputError):
        svc.start_training("ok", "blob", [("a.ply", m)])
    with pytest.raises(UnsupportedFormatError):
        svc.start_training("ok", "blob", [("a.ply", m), ("b.exe", m)])
    with pytest.raises(InvalidInputError):
        svc.start_training("../evil", "blob", [("a.ply", m), ("b.ply", m)])
    with pytest.raises(InvalidInputError):
        svc.start_training("ok", "blob", [("a.ply", m), ("b.ply", m)], {"points": True})
    with pytest.raises(InvalidInputError):
        svc.start_training("ok", "blob", [("a.ply", m), ("b.ply", m)], {"canonical": "zzz"})
    with pytest.raises(NotFoundError):
        svc.job("0" * 32)
    with pytest.raises(NotFoundError):
        svc.job("../x")


def test_training_job_reports_unreadable_meshes(svc: Service) -> None:
    m = mesh_bytes(blob_meshes(1)["blob_000"])
    job_id = svc.start_training(
        "broken2", "blob", [("a.ply", m), ("b.ply", b"ply\ngarbage")], {"points": 50}
    )
    j = wait_job(svc, job_id)
    assert j["state"] == "failed"
    assert "b" in j["error"]
    assert "broken2" not in svc.model_names()
    assert not (svc.models_dir / "broken2").exists()


def test_grasp_and_warp_bounds_keep_results_finite(svc: Service) -> None:
    far = [{"name": "g", "poses": [{"name": "p", "position": [1e7, 0.0, 0.0]}]}]
    with pytest.raises(InvalidInputError):
        svc.put_grasps("blob", far, svc.get_grasps("blob")[0])
    huge = [
        {"name": "g", "poses": [{"name": "p", "position": [0, 0, 0], "params": {"opening": 1e300}}]}
    ]
    with pytest.raises(InvalidInputError):
        svc.put_grasps("blob", huge, svc.get_grasps("blob")[0])
    q = svc.model_info("blob")["q"]
    with pytest.raises(InvalidInputError):
        svc.warp("blob", [0.0] * q, far[0]["poses"])
    # numpy scalars and arrays are accepted (the viewer passes them)
    out = svc.warp(
        "blob",
        np.zeros(q),
        GRASPS[0]["poses"],
        rotation=np.array([1.0, 0, 0, 0]),
        translation=np.zeros(3),
        scale=np.float32(1.0),
    )
    assert len(out) == 2
    assert svc.interpolate("blob", "blob_001", "blob_002", np.float32(0.5))["alpha"] == 0.5


def test_default_model_is_the_configured_one_if_loaded_else_the_first(models_dir: Path) -> None:
    shutil.copytree(models_dir / "blob", models_dir / "zeta")
    with Service(models_dir, default_model="zeta") as s:
        assert s.model_names() == ["blob", "zeta"]
        assert s.default_model_name() == "zeta"
    with Service(models_dir) as s:  # the default, "mug", is not in this folder
        assert s.default_model_name() == "blob"
