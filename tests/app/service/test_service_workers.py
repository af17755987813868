"""app/service/workers.py (through the facade): the fit time limit kills a worker process and a
new one takes over; a full pool answers ServiceBusyError."""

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
