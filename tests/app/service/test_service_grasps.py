"""app/service/grasps.py (through the facade): versioned atomic saves, conflicts, warping.

The reference numbers come from the model's stored arrays through METHOD.md's closed forms
(deformed shape C + B0 + Σ x_k B_k; the field v(p) = Σ_m g(c_m, p) W_m), and from known rigid
transforms applied to exact model shapes, never from the service's own earlier output.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest
from shapespace.app.service import Service
from shapespace.core.errors import ConflictError, InvalidInputError
from shapespace.core.transforms import matrix_to_quaternion

from tests._service_models import GRASPS, arrays, card, reference_field, rotation_z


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
