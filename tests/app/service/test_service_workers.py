"""app/service/workers.py (through the facade): the fit time limit kills a worker process and a
new one takes over; a full pool answers ServiceBusyError; stopping the workers mid-fit starts no
new one."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
from shapespace.app.service import FitTimeoutError, Service, ServiceBusyError

from tests._service_models import SLOW, exact_observation, slow_cloud


def test_fit_time_limit_kills_the_worker_and_recovers(models_dir: Path) -> None:
    with Service(models_dir, max_concurrent_fits=1, fit_timeout_s=0.3) as svc:
        svc.warm_up()
        worker = svc._pool.workers[0]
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


def test_stopping_the_workers_mid_fit_starts_no_new_worker(models_dir: Path) -> None:
    """A fit in flight when the workers stop (the service closing) is answered busy; its
    worker is not replaced by a fresh process (none outlives the stop) and is never driven
    by two threads at once; the next fit starts a worker again."""
    with Service(models_dir, max_concurrent_fits=1, fit_timeout_s=60) as svc:
        svc.warm_up()
        old = svc._pool.workers[0].pid
        errors: list[BaseException] = []

        def fit() -> None:
            try:
                svc.complete("blob", slow_cloud(), SLOW)
            except BaseException as exc:  # noqa: BLE001 - the test reads it
                errors.append(exc)

        t = threading.Thread(target=fit)
        t.start()
        deadline = time.monotonic() + 10
        while svc.busy()["running_fits"] == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)  # the fit runs in the worker
        svc._pool.stop(timeout_s=0.0)  # as Service.close, not waiting for the fit to end
        t.join(30)
        assert not t.is_alive()
        assert len(errors) == 1 and isinstance(errors[0], ServiceBusyError), errors
        assert "stopped during this request" in str(errors[0])
        assert svc._pool.workers[0].pid is None  # no fresh worker was started for it
        try:
            import os

            os.kill(old, 0)
            alive = open(f"/proc/{old}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"
        except ProcessLookupError:
            alive = False
        assert not alive
        obs = exact_observation(svc, np.zeros(svc.model_info("blob")["q"]), np.eye(3), np.zeros(3))
        assert svc.complete("blob", obs, {"starts": 2})["fit_quality"] > 0.9  # usable again
