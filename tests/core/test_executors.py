"""core.executors: the local pool, a real Dask cluster on loopback, and training / evaluation
through it giving exactly the local results.

The cluster is real: a ``dask scheduler`` and two ``dask worker`` processes
(``--nworkers 1 --nthreads 1``) started as subprocesses on 127.0.0.1 at free ports, stopped at
the end of the module.
"""

from __future__ import annotations

import csv
import io
import os
import socket
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from shapespace.core import executors
from shapespace.core.errors import InvalidInputError

distributed = pytest.importorskip("distributed")


# --------------------------------------------------------------------------------------------
# task functions (top level: worker processes import them)


def _square_and_pid(x: int) -> tuple[int, int]:
    return x * x, os.getpid()


def _scaled_sum(shared: np.ndarray, k: float) -> float:
    return float(k * shared.sum())


def _fail_on(x: int, bad: int) -> int:
    if x == bad:
        raise ValueError(f"task {x} failed")
    time.sleep(0.01)
    return x


def _blas_threads() -> int:
    from threadpoolctl import threadpool_info

    return max((i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"),
               default=1)


# --------------------------------------------------------------------------------------------
# without a cluster


def test_resolve_scheduler_argument_environment_and_errors(monkeypatch):
    monkeypatch.delenv(executors.SCHEDULER_ENV, raising=False)
    assert executors.resolve_scheduler(None) is None
    assert executors.resolve_scheduler("tcp://127.0.0.1:8786") == "tcp://127.0.0.1:8786"
    monkeypatch.setenv(executors.SCHEDULER_ENV, "tcp://localhost:9000")
    assert executors.resolve_scheduler(None) == "tcp://localhost:9000"
    assert executors.resolve_scheduler("") is None  # an empty argument forces local
    for bad in ("localhost:8786", "http://x:1", "tcp://", "tcp://a b:1", "tcp://h:1/x"):
        with pytest.raises(InvalidInputError):
            executors.resolve_scheduler(bad)


def test_local_executor_is_a_process_pool_with_one_blas_thread(monkeypatch):
    monkeypatch.delenv(executors.SCHEDULER_ENV, raising=False)
    ex = executors.make_executor(None, 2)
    try:
        assert isinstance(ex, ProcessPoolExecutor)
        assert ex.submit(_blas_threads).result() == 1
        assert ex.submit(_square_and_pid, 3).result()[1] != os.getpid()
    finally:
        ex.shutdown()
    with pytest.raises(InvalidInputError):
        executors.make_executor(None, 0)


def test_run_keyed_results_by_key_in_task_order(monkeypatch):
    monkeypatch.delenv(executors.SCHEDULER_ENV, raising=False)
    keys = [("b", 2), ("a", 1), ("c", 0), ("z", 9), ("y", 5)]
    tasks = {k: (k[1],) for k in keys}
    out = executors.run_keyed(_square_and_pid, tasks, workers=2, progress=False)
    assert list(out) == keys
    assert {k: v[0] for k, v in out.items()} == {k: k[1] ** 2 for k in keys}
    shared = np.arange(10.0)
    got = executors.run_keyed(_scaled_sum, {i: (float(i),) for i in range(4)}, workers=2,
                              shared=shared, progress=False)
    assert got == {i: 45.0 * i for i in range(4)}
    assert executors.run_keyed(_square_and_pid, {}, progress=False) == {}


def test_run_keyed_reraises_the_failing_task():
    with pytest.raises(ValueError, match="task 3 failed"):
        executors.run_keyed(_fail_on, {i: (i, 3) for i in range(8)}, scheduler="", workers=2,
                            progress=False)


def test_unreachable_scheduler_is_a_clear_error():
    port = _free_port()  # nothing listens there
    t0 = time.monotonic()
    with pytest.raises(InvalidInputError, match="cannot connect"):
        executors.make_executor(f"tcp://127.0.0.1:{port}", timeout=1.0)
    assert time.monotonic() - t0 < 15


# --------------------------------------------------------------------------------------------
# a real cluster on loopback


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def cluster():
    """``tcp://127.0.0.1:PORT`` of a scheduler with 2 single-threaded worker processes."""
    from distributed import Client

    dask = str(Path(sys.executable).parent / "dask")
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    # Task functions travel by name: the workers import this module as pytest does (with
    # tests/ on the path); shapespace itself is installed.
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parent))
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "env": env}
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], **quiet)]
    try:
        for _ in range(2):
            procs.append(subprocess.Popen(
                [dask, "worker", address, "--nworkers", "1", "--nthreads", "1",
                 "--host", "127.0.0.1", "--no-dashboard", "--memory-limit", "0"], **quiet))
        deadline = time.monotonic() + 60
        while True:
            try:
                with Client(address, timeout=5) as client:
                    client.wait_for_workers(2, timeout=60)
                break
            except OSError:
                if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
                    raise
                time.sleep(0.3)
        yield address
    finally:
        try:  # the scheduler stops its workers (quicker than SIGTERM to each nanny)
            with Client(address, timeout=5) as client:
                client.shutdown()
        except Exception:  # noqa: BLE001 - signals below stop whatever is left
            pass
        for p in procs:
            for stop in (None, p.terminate, p.kill):
                if stop is not None:
                    stop()
                try:
                    p.wait(timeout=10)
                    break
                except subprocess.TimeoutExpired:
                    continue


def test_cluster_executor_runs_tasks_on_both_workers(cluster):
    ex = executors.make_executor(cluster)
    try:
        assert isinstance(ex, executors.ClusterExecutor) and ex.workers == 2
        out = executors.run_keyed(_square_and_pid, {i: (i,) for i in range(40)}, executor=ex,
                                  progress=False)
        assert [v[0] for v in out.values()] == [i * i for i in range(40)]
        pids = {v[1] for v in out.values()}
        assert len(pids) == 2 and os.getpid() not in pids  # really on the two workers
        assert ex.submit(_blas_threads).result() == 1
        shared = np.arange(1000.0)
        got = executors.run_keyed(_scaled_sum, {i: (float(i),) for i in range(6)}, executor=ex,
                                  shared=shared, progress=False)
        assert got == {i: float(i * shared.sum()) for i in range(6)}
        with pytest.raises(ValueError, match="task 5 failed"):
            executors.run_keyed(_fail_on, {i: (i, 5) for i in range(10)}, executor=ex,
                                progress=False)
    finally:
        ex.shutdown()


def _npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _card(path: Path) -> dict:
    import json

    card = json.loads(path.read_text())
    card.pop("created", None)
    return card


@pytest.fixture(scope="module")
def mugs(tmp_path_factory) -> Path:
    from shapespace.core.data.categories import generate

    folder = tmp_path_factory.mktemp("mugs")
    generate("mug", 12, 3, folder)
    return folder


def test_train_through_the_cluster_equals_the_local_run(cluster, mugs, tmp_path, monkeypatch,
                                                        capsys):
    from shapespace.app.cli import main

    # 12 instances: the shortlist search (sample pass + shortlist) runs, then registrations
    common = ["--points", "60", "--max-iterations", "30", "--canonical", "auto", "--quiet",
              "--name", "mugs"]
    monkeypatch.delenv(executors.SCHEDULER_ENV, raising=False)
    assert main(["train", str(mugs), "--out", str(tmp_path / "local"), "--workers", "2",
                 *common]) == 0
    assert main(["train", str(mugs), "--out", str(tmp_path / "dask"), "--scheduler", cluster,
                 *common]) == 0
    out = capsys.readouterr().out
    assert f"on {cluster}" in out and "shortlist search" in out
    local, dist = _npz(tmp_path / "local" / "arrays.npz"), _npz(tmp_path / "dask" / "arrays.npz")
    assert sorted(local) == sorted(dist)
    for k in local:
        np.testing.assert_array_equal(local[k], dist[k], err_msg=k)
    card_local, card_dist = _card(tmp_path / "local" / "model.json"), _card(
        tmp_path / "dask" / "model.json")
    for key in sorted(set(card_local) | set(card_dist)):
        assert card_local.get(key) == card_dist.get(key), key
    assert card_local["canonical_selection"]["search"] == "shortlist"
    # the environment variable sends the same work to the cluster
    monkeypatch.setenv(executors.SCHEDULER_ENV, cluster)
    assert main(["train", str(mugs), "--out", str(tmp_path / "env"), *common]) == 0
    assert f"on {cluster}" in capsys.readouterr().out
    env = _npz(tmp_path / "env" / "arrays.npz")
    for k in local:
        np.testing.assert_array_equal(local[k], env[k], err_msg=k)


def _csv_rows(path: Path) -> list[dict[str, str]]:
    rows = list(csv.DictReader(io.StringIO(path.read_text())))
    for r in rows:
        r.pop("seconds", None)  # timing, the one column that may differ
    return rows


def test_evaluate_quick_through_the_cluster_equals_the_local_run(cluster, mugs, tmp_path,
                                                                 monkeypatch):
    from shapespace.app.cli import main

    monkeypatch.delenv(executors.SCHEDULER_ENV, raising=False)
    model = tmp_path / "model"
    assert main(["train", str(mugs), "--out", str(model), "--points", "80", "--canonical",
                 "mug_000", "--components", "4", "--max-iterations", "30", "--quiet"]) == 0
    test_dir = tmp_path / "test"
    from shapespace.core.data.categories import generate

    generate("mug", 2, 1000, test_dir)  # index 1 is held out (index 0 is skipped)
    common = ["--quick", "--partial-views", "1", "--no-progress"]
    assert main(["evaluate", str(model), str(test_dir), "--out", str(tmp_path / "r_local"),
                 "--workers", "2", *common]) == 0
    assert main(["evaluate", str(model), str(test_dir), "--out", str(tmp_path / "r_dask"),
                 "--scheduler", cluster, *common]) == 0
    local, dist = _csv_rows(tmp_path / "r_local" / "fits.csv"), _csv_rows(
        tmp_path / "r_dask" / "fits.csv")
    assert len(local) > 10 and local == dist
    assert not any(r.get("failed") for r in local)
