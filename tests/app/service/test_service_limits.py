"""Bounded work in the service, and the unit check.

Uploads decoded in the fit worker under its memory and time limits; grasp sets bounded and
warped in the worker; names full-matched; training in a separate process with a time limit,
a memory bound, cancellation and records that survive a restart; a killed worker retried
once, then 503; clouds of an impossible scale refused (stale private job folders:
``test_service_job_folders.py``).
"""

from __future__ import annotations

import json
import os
import signal
import struct
import threading
import time
from pathlib import Path

import numpy as np
import psutil
import pytest
import trimesh
from shapespace.app.service import (
    FitTimeoutError,
    PayloadTooLargeError,
    Service,
    ServiceBusyError,
    TrainingOptions,
)
from shapespace.app.service.training_worker import MAX_SAMPLING_FACES, decimated
from shapespace.app.service.validation import (
    MAX_GRASP_POSES,
    MAX_GRASPS,
    is_job_id,
    rms_radius,
    scale_factor,
    validate_category,
    validate_model_name,
)
from shapespace.core.data.formats import lzf_compress
from shapespace.core.errors import InvalidInputError

from tests._service_models import (
    GRASPS,
    SLOW,
    blob_meshes,
    exact_observation,
    mesh_bytes,
    slow_cloud,
    wait_job,
)


def pcd_of_zeros(n: int) -> bytes:
    """A ``binary_compressed`` PCD of ``n`` points at the origin: ~137x smaller than decoded."""
    usize = n * 12
    comp = lzf_compress(b"\0" * usize)
    head = (
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary_compressed\n"
    ).encode()
    return head + struct.pack("<II", len(comp), usize) + comp


def observation(svc: Service, deg: float = 0.0) -> np.ndarray:
    q = svc.model_info("blob")["q"]
    t = np.deg2rad(deg)
    R = np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1.0]])
    return exact_observation(svc, np.zeros(q), R, np.array([0.3, -0.1, 0.02]))


# ----------------------------------------------------------------------------- 1, 7: uploads


def test_a_compressed_pcd_is_decoded_in_the_worker_under_its_memory_bound(
    models_dir: Path,
) -> None:
    bomb = pcd_of_zeros(1 << 24)  # 2.3 MB that decode to 201 MB (and 403 MB as float64)
    me = psutil.Process()
    with Service(models_dir, fit_memory_mb=700, max_upload_bytes=8 << 20) as svc:
        svc.warm_up()
        rss0 = me.memory_info().rss
        with pytest.raises(PayloadTooLargeError, match="memory"):
            svc.complete_bytes("blob", bomb, "x.pcd")
        assert me.memory_info().rss - rss0 < 64 << 20  # nothing decoded in this process
        # the worker that ran out of memory still answers
        assert svc.complete("blob", observation(svc), {"starts": 2})["fit_quality"] > 0.9


def test_the_viewers_uploads_are_decoded_in_the_worker_too(models_dir: Path) -> None:
    """``Service.parse_cloud`` (the viewer's upload path) decodes in a fit worker: the same
    points as ``core.data.io``, and a bomb costs the worker, not this process."""
    from shapespace.core.data.io import cloud_to_bytes, parse_cloud

    pts = np.random.default_rng(0).normal(0, 0.05, (500, 3))
    me = psutil.Process()
    with Service(models_dir, fit_memory_mb=700, max_upload_bytes=8 << 20) as svc:
        svc.warm_up()
        for fmt in ("ply", "pcd", "xyz"):
            data = cloud_to_bytes(pts, fmt)
            got, _ = svc.parse_cloud(data, f"view.{fmt}")
            np.testing.assert_array_equal(got, parse_cloud(data, fmt=fmt))
        rss0 = me.memory_info().rss
        with pytest.raises(PayloadTooLargeError, match="memory"):
            svc.parse_cloud(pcd_of_zeros(1 << 24), "x.pcd")
        assert me.memory_info().rss - rss0 < 64 << 20
        with pytest.raises(InvalidInputError, match="empty"):
            svc.parse_cloud(b"", "x.ply")


def test_decoding_an_upload_counts_against_the_fit_time_limit(models_dir: Path) -> None:
    with Service(models_dir, fit_timeout_s=0.05) as svc:
        svc.warm_up()
        with pytest.raises(FitTimeoutError):
            svc.complete_bytes("blob", pcd_of_zeros(1 << 23), "x.pcd")


def test_a_declared_size_beyond_what_lzf_can_hold_is_refused(models_dir: Path) -> None:
    data = bytearray(pcd_of_zeros(1000))
    i = data.index(b"binary_compressed\n") + len(b"binary_compressed\n")
    struct.pack_into("<I", data, i + 4, 1 << 31)  # declared: 2 GiB
    with Service(models_dir) as svc:
        t0 = time.perf_counter()
        with pytest.raises(InvalidInputError):
            svc.complete_bytes("blob", bytes(data), "x.pcd")
        assert time.perf_counter() - t0 < 5


# ----------------------------------------------------------------------------- 3: grasps


def test_grasp_sets_are_bounded_to_what_a_gripper_needs(models_dir: Path) -> None:
    pose = GRASPS[0]["poses"][1]
    with Service(models_dir) as svc:
        too_many = [{"name": f"g{i}", "poses": [pose]} for i in range(MAX_GRASPS + 1)]
        with pytest.raises(InvalidInputError, match="at most"):
            svc.put_grasps("blob", too_many, svc.get_grasps("blob")[0])
        too_long = [{"name": "g", "poses": [pose] * (MAX_GRASP_POSES + 1)}]
        with pytest.raises(InvalidInputError, match="at most"):
            svc.put_grasps("blob", too_long, svc.get_grasps("blob")[0])
        # the largest set allowed is warped by every fit, in the worker, in well under a second
        most = [{"name": f"g{i}", "poses": [pose] * MAX_GRASP_POSES} for i in range(MAX_GRASPS)]
        v = svc.get_grasps("blob")[0]
        assert svc.put_grasps("blob", most, v) == v + 1
        svc.warm_up()
        obs = observation(svc)
        svc.complete("blob", obs, {"starts": 2})  # the worker loads the model
        t0 = time.perf_counter()
        out = svc.complete("blob", obs, {"starts": 2})
        assert time.perf_counter() - t0 < 3.0
        assert len(out["grasps"]) == MAX_GRASPS
        assert all(len(g["poses"]) == MAX_GRASP_POSES for g in out["grasps"])


# ----------------------------------------------------------------------------- 5: names


@pytest.mark.parametrize("bad", ["evil\n", "mug\n", "a\nb", "mug\r\n"])
def test_names_with_a_trailing_newline_are_refused(models_dir: Path, bad: str) -> None:
    with pytest.raises(InvalidInputError):
        validate_model_name(bad)
    with pytest.raises(InvalidInputError):
        validate_category(bad)
    assert not is_job_id("0" * 32 + "\n")
    files = {f"{k}.ply": mesh_bytes(m) for k, m in list(blob_meshes(1).items())[:2]}
    with Service(models_dir) as svc:
        with pytest.raises(InvalidInputError):
            svc.start_training(bad, "blob", files)
        with pytest.raises(InvalidInputError):
            svc.start_training("fine", bad, files)
        with pytest.raises(InvalidInputError):  # grasp names (core.data.grasps) too
            svc.put_grasps("blob", [{"name": "side\n", "poses": GRASPS[0]["poses"]}],
                           svc.get_grasps("blob")[0])
    assert sorted(p.name for p in models_dir.iterdir()) == ["Bad.Name", "blob", "broken"]


# ----------------------------------------------------------------------------- 6: training


def train_files() -> dict[str, bytes]:
    return {f"{k}.ply": mesh_bytes(m) for k, m in blob_meshes(2).items()}


OPTS = TrainingOptions(points=50, canonical="blob_000", max_iterations=30)


def test_training_runs_in_a_separate_process_with_a_time_limit(models_dir: Path) -> None:
    with Service(models_dir, train_timeout_s=0.5) as svc:
        me = os.getpid()
        job_id = svc.start_training("quick", "blob", train_files(), OPTS)
        children = set()

        def command(p: psutil.Process) -> str:
            # a child killed at its time limit can be a zombie (or gone) before it is reaped
            try:
                return " ".join(p.cmdline())
            except (psutil.ZombieProcess, psutil.NoSuchProcess, psutil.AccessDenied):
                return ""

        t0 = time.monotonic()
        while svc.job(job_id)["state"] in ("queued", "running") and time.monotonic() - t0 < 30:
            children |= {
                p.pid for p in psutil.Process(me).children()
                if "training_worker" in command(p)
            }
            time.sleep(0.05)
        j = wait_job(svc, job_id)
        assert j["state"] == "failed" and "longer than 0.5 s" in j["error"], j
        assert children  # it ran in a child process, not in the server
        assert not (models_dir / "quick").exists()
        assert not list(models_dir.glob(".quick.*"))


def test_training_has_a_memory_bound(models_dir: Path) -> None:
    with Service(models_dir, train_memory_mb=150) as svc:
        j = wait_job(svc, svc.start_training("small", "blob", train_files(), OPTS))
        assert j["state"] == "failed", j
        assert not (models_dir / "small").exists()


def test_a_running_job_can_be_cancelled_and_leaves_nothing(models_dir: Path) -> None:
    with Service(models_dir) as svc:
        job_id = svc.start_training("gone", "blob", train_files(), OPTS)
        t0 = time.monotonic()
        while svc.job(job_id)["state"] != "running" and time.monotonic() - t0 < 30:
            time.sleep(0.02)
        out = svc.cancel_job(job_id)
        assert out["state"] == "cancelled"
        time.sleep(1.0)  # the job's thread has stopped its process and cleaned up
        assert svc.job(job_id)["state"] == "cancelled"
        assert not (models_dir / "gone").exists() and "gone" not in svc.model_names()
        assert not (svc.jobs_dir / job_id).exists()
        # the name is free again, and a finished job's record can be removed
        j = wait_job(svc, svc.start_training("gone", "blob", train_files(), OPTS))
        assert j["state"] == "done", j
        svc.cancel_job(j["id"])
        with pytest.raises(Exception, match="unknown job"):
            svc.job(j["id"])


def test_job_records_survive_a_restart(models_dir: Path, tmp_path: Path) -> None:
    jobs = tmp_path / "jobs"
    with Service(models_dir, jobs_dir=jobs) as svc:
        done = wait_job(svc, svc.start_training("kept", "blob", train_files(), OPTS))
        assert done["state"] == "done"
    # a job cut off by a crash: its record says running, its staged uploads are still there
    cut = {**done, "id": "f" * 32, "name": "cut", "state": "running", "result": None}
    (jobs / f"{'f' * 32}.json").write_text(json.dumps(cut))
    (jobs / ("f" * 32)).mkdir()
    with Service(models_dir, jobs_dir=jobs) as again:
        assert again.job(done["id"]) == done
        j = again.job("f" * 32)
        assert j["state"] == "failed" and "stopped before" in j["error"]
        assert not (jobs / ("f" * 32)).exists()


def test_huge_meshes_are_decimated_before_sampling() -> None:
    big = trimesh.creation.icosphere(subdivisions=7)  # 327,680 faces
    small, changed = decimated(big)
    assert changed and len(small.faces) <= 2 * MAX_SAMPLING_FACES
    # the same surface: every decimated vertex lies near the unit sphere
    np.testing.assert_allclose(np.linalg.norm(small.vertices, axis=1), 1.0, atol=0.02)
    same, changed = decimated(trimesh.creation.icosphere(subdivisions=2))
    assert not changed and len(same.faces) == 320


# ----------------------------------------------------------------------------- 9: dead workers


def _busy_worker_pid(svc: Service, old: int | None = None, timeout: float = 20.0) -> int:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if svc.busy()["running_fits"]:
            pid = svc._pool.workers[0].pid
            if pid is not None and pid != old:
                return pid
        time.sleep(0.01)
    raise AssertionError("no busy worker")


def test_a_worker_killed_mid_fit_is_retried_on_a_fresh_one(models_dir: Path) -> None:
    with Service(models_dir, max_concurrent_fits=1, fit_timeout_s=60) as svc:
        svc.warm_up()
        result: dict = {}
        t = threading.Thread(
            target=lambda: result.update(svc.complete("blob", observation(svc), {"starts": 64})))
        t.start()
        pid = _busy_worker_pid(svc)
        os.kill(pid, signal.SIGKILL)
        t.join(60)
        assert result["fit_quality"] > 0.9  # the retry on a fresh worker answered
        assert svc._pool.workers[0].pid not in (None, pid)


def test_a_worker_dying_twice_answers_busy(models_dir: Path) -> None:
    with Service(models_dir, max_concurrent_fits=1, fit_timeout_s=60) as svc:
        svc.warm_up()
        errors: list = []

        def fit() -> None:
            try:
                svc.complete("blob", slow_cloud(), SLOW)
            except Exception as exc:
                errors.append(exc)

        t = threading.Thread(target=fit)
        t.start()
        pid = _busy_worker_pid(svc)
        os.kill(pid, signal.SIGKILL)
        os.kill(_busy_worker_pid(svc, old=pid), signal.SIGKILL)
        t.join(60)
        assert len(errors) == 1 and isinstance(errors[0], ServiceBusyError), errors
        assert "try again" in str(errors[0])


# ----------------------------------------------------------------------------- scale


def test_a_cloud_in_millimetres_is_refused_with_the_reason(models_dir: Path) -> None:
    with Service(models_dir) as svc:
        obs = observation(svc)
        with pytest.raises(InvalidInputError, match="millimetres") as e:
            svc.complete("blob", obs * 1000.0, {"starts": 2})
        assert "RMS radius" in str(e.value) and "[0.2, 5]" in str(e.value)
        with pytest.raises(InvalidInputError, match="RMS radius"):  # far too small too
            svc.complete("blob", obs * 0.01, {"starts": 2})
        # with rescale the fit runs in metres and answers in the cloud's own units (mm)
        out = svc.complete("blob", obs * 1000.0, {"starts": 2, "rescale": True})
        ref = svc.complete("blob", obs, {"starts": 2})
        assert any("rescaled by 0.001" in n for n in out["notes"])
        np.testing.assert_allclose(out["translation"], np.array(ref["translation"]) * 1000,
                                   rtol=1e-3, atol=1e-3)
        np.testing.assert_allclose(out["points"], np.array(ref["points"]) * 1000, atol=1e-2)


def test_scale_factor_bounds() -> None:
    rng = np.random.default_rng(0)
    p = rng.normal(size=(500, 3)) * 0.05
    r = rms_radius(p)
    np.testing.assert_allclose(r, np.sqrt(((p - p.mean(0)) ** 2).sum(1).mean()))
    assert scale_factor(p, r) == 1.0
    assert scale_factor(p, r / 4.9) == 1.0 and scale_factor(p, r / 0.21) == 1.0
    with pytest.raises(InvalidInputError):
        scale_factor(p, r / 5.1)
    assert scale_factor(p * 1000, r, rescale=True) == pytest.approx(1e-3)
    assert scale_factor(p * 100, r, rescale=True) == pytest.approx(1e-2)
