"""app/service/completion.py (through the facade): fits of known transforms, cloud uploads,
rejected clouds and options.

The reference numbers come from the model's stored arrays through METHOD.md's closed forms
(deformed shape C + B0 + Σ x_k B_k; the field v(p) = Σ_m g(c_m, p) W_m), and from known rigid
transforms applied to exact model shapes, never from the service's own earlier output.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from shapespace.app.service import PayloadTooLargeError, Service
from shapespace.core.errors import InvalidInputError, NotFoundError, UnsupportedFormatError
from shapespace.core.transforms import quaternion_to_matrix

from tests._service_models import GRASPS, arrays, exact_observation, rotation_z


@pytest.fixture(scope="module")
def ro_svc(trained_dir: Path):
    """One service (and its warm fit workers) for the tests that only read and fit."""
    s = Service(trained_dir, fit_timeout_s=60, queue_timeout_s=30)
    yield s
    s.close()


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
        "suspect",
        "reasons",
        "coverage",
        "alternatives",
        "frame",  # the one result schema: which frame, which copy of the model
        "source",
        "folder",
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


@pytest.mark.parametrize("fmt", ["ply", "pcd", "xyz", "npy"])
def test_complete_bytes_reads_every_format(ro_svc: Service, trained_dir: Path, fmt: str) -> None:
    from shapespace.core.data.io import cloud_to_bytes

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
