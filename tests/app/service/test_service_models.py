"""app/service/models.py (through the facade): the registry, info, canonical, shape, interpolate.

The reference numbers come from the model's stored arrays through METHOD.md's closed forms
(deformed shape C + B0 + Σ x_k B_k; the field v(p) = Σ_m g(c_m, p) W_m), and from known rigid
transforms applied to exact model shapes, never from the service's own earlier output.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from shapespace.app.service import Service
from shapespace.core.errors import InvalidInputError, NotFoundError

from tests._service_models import arrays, card, reference_field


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
        "source": "user",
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
    assert info["source"] == "user" and info["folder"] == str((models_dir / "blob").resolve())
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



def test_default_model_is_the_configured_one_if_loaded_else_the_first(models_dir: Path) -> None:
    shutil.copytree(models_dir / "blob", models_dir / "zeta")
    with Service(models_dir, default_model="zeta") as s:
        assert s.model_names() == ["blob", "zeta"]
        assert s.default_model_name() == "zeta"
    with Service(models_dir) as s:  # the default, "mug", is not in this folder
        assert s.default_model_name() == "blob"


def test_a_model_trained_into_the_folder_while_serving_is_listed_and_announced(svc, models_dir,
                                                                               tmp_path):
    """What ``shapespace train --out <models folder>/<name>`` does while ``serve`` runs: the
    list has it at once, and the watch announces it to the viewer without a request."""
    import queue
    import shutil

    from tests._service_models import train_blob

    events: queue.Queue = queue.Queue()
    svc.add_listener(lambda event, name: events.put((event, name)))
    assert "blob2" not in svc.model_names()
    staged = tmp_path / "staged"
    train_blob(staged, name="blob2")
    shutil.copytree(staged / "blob2", models_dir / ".blob2.tmp")  # as save_model: then a rename
    (models_dir / ".blob2.tmp").rename(models_dir / "blob2")
    assert "blob2" in [m["name"] for m in svc.list_models()]
    assert events.get(timeout=1) == ("model_added", "blob2")
    assert svc.refresh_models() == []  # loaded once, not again
    # a second one, found by the watch alone
    train_blob(staged, name="blob3")
    unwatch = svc.watch_models(interval_s=0.1)
    try:
        shutil.copytree(staged / "blob3", models_dir / "blob3")
        assert events.get(timeout=10) == ("model_added", "blob3")
    finally:
        unwatch()
    assert "blob3" in svc.model_names()
    # a broken folder is skipped with a log line, once
    (models_dir / "half_written").mkdir()
    (models_dir / "half_written" / "arrays.npz").write_bytes(b"not a zip")
    assert svc.refresh_models() == [] and svc.refresh_models() == []
    assert "half_written" not in svc.model_names()


def test_scans_at_once_load_a_new_folder_once(svc, models_dir, tmp_path):
    """The watch thread and a request scanning at the same moment: one load, one announcement."""
    import queue
    import threading

    from tests._service_models import train_blob

    events: queue.Queue = queue.Queue()
    svc.add_listener(lambda event, name: events.put((event, name)))
    train_blob(tmp_path / "staged", name="blob4")
    shutil.copytree(tmp_path / "staged" / "blob4", models_dir / "blob4")
    start = threading.Barrier(4)
    found: list[list[str]] = []

    def scan() -> None:
        start.wait()
        found.append(svc.refresh_models())

    threads = [threading.Thread(target=scan) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    assert sorted(sum(found, [])) == ["blob4"]  # loaded by exactly one of the four scans
    assert events.get(timeout=1) == ("model_added", "blob4")
    assert events.empty()


def test_a_training_job_finding_its_model_loaded_by_the_watch_loads_it_once(svc, models_dir,
                                                                            tmp_path):
    """A REST training job's result appears in the folder before the job adds it; when the
    watch has loaded it first, the job's ``add_folder(..., if_changed=True)`` neither loads
    nor announces it again."""
    import queue

    from tests._service_models import train_blob

    events: queue.Queue = queue.Queue()
    svc.add_listener(lambda event, name: events.put((event, name)))
    train_blob(tmp_path / "staged", name="blob5")
    shutil.copytree(tmp_path / "staged" / "blob5", models_dir / "blob5")
    assert svc.refresh_models() == ["blob5"]
    registry = svc._registry  # the job calls it there (app.service.training)
    before = registry.entry("blob5")
    assert registry.add_folder(models_dir / "blob5", if_changed=True) == "blob5"
    assert registry.entry("blob5") is before  # not loaded again
    assert events.get(timeout=1) == ("model_added", "blob5")
    assert events.empty()
