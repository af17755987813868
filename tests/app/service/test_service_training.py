"""app/service/training.py (through the facade): a training job end to end, rejected requests,
failing jobs, one winner among concurrent jobs for one name."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest
from shapespace.app.service import Service, TrainingOptions
from shapespace.core.errors import (
    ConflictError,
    InvalidInputError,
    NotFoundError,
    UnsupportedFormatError,
)

from tests._service_models import blob_meshes, mesh_bytes, wait_job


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
    # staged uploads removed; what stays is the job's record and the (empty) uploads folder
    assert {p.name for p in svc.jobs_dir.iterdir()} == {"owner.pid", "uploads", f"{job_id}.json"}
    assert not any(svc.uploads_dir.iterdir())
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



def test_concurrent_jobs_for_one_name_have_one_winner(svc: Service) -> None:
    m = mesh_bytes(blob_meshes(1)["blob_000"])
    files = [("a.ply", m), ("b.ply", m)]
    results: list[object] = []
    go = threading.Event()

    def start() -> None:
        go.wait()
        try:
            results.append(svc.start_training("twin", "blob", files, {"points": 50}))
        except ConflictError as exc:
            results.append(exc)

    threads = [threading.Thread(target=start) for _ in range(6)]
    for t in threads:
        t.start()
    go.set()
    for t in threads:
        t.join()
    ids = [r for r in results if isinstance(r, str)]
    assert len(ids) == 1 and len(results) == 6
    wait_job(svc, ids[0])
    # finished (done or failed), the name stays taken while its model exists
    if "twin" in svc.model_names():
        with pytest.raises(ConflictError):
            svc.start_training("twin", "blob", files, {"points": 50})
