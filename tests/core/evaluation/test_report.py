"""Tests of core/evaluation/report.py: the CSV round trip, the labels and numbers of the summary,
the quality-kept rate."""

from __future__ import annotations

import math

import pytest
from shapespace.core.evaluation.report import (
    CSV_COLUMNS,
    _kept_rate,
    _level_label,
    _num,
    rows_from_csv,
    rows_to_csv,
)

PI = math.pi


def test_kept_rate_compares_with_the_same_clean_fit():

    def row(view, kind, err):
        return {"instance": "a", "view": view, "method": "cls", "perturbation": kind,
                "error": err}

    rows = [row("full", "none", 1.0), row("p", "none", 10.0),
            row("full", "rotation", 1.9), row("full", "rotation", 2.1), row("p", "rotation", 15.0)]
    assert _kept_rate(rows, rows[2:]) == pytest.approx(2 / 3)


def test_csv_round_trip_keeps_every_value():
    rows = [
        {"model": "mug", "instance": "a", "method": "cls", "view": "full", "view_type": "full",
         "perturbation": "none", "level": 0.0, "error": 1.2345678901234567e-05, "chamfer": 0.1,
         "rms_mm": 3.5, "success": 1, "seconds": 0.25, "observed_points": 599, "start": "yaw=0deg"},
        {"model": "mug", "instance": "a", "method": "cpd", "view": "partial_0",
         "perturbation": "rotation", "level": PI / 8, "grasp_position_mm": math.nan,
         "failed": "InvalidInputError: x, y"},
    ]
    text = rows_to_csv(rows)
    assert text.splitlines()[0] == ",".join(CSV_COLUMNS)
    back = rows_from_csv(text)
    # floats are written with repr: read back bit for bit; nan and missing cells are left out
    want0 = dict(rows[0])
    assert back[0] == want0
    want1 = {k: v for k, v in rows[1].items() if k != "grasp_position_mm"}
    assert back[1] == want1
    assert rows_to_csv(back) == text


def test_level_labels_and_numbers():
    assert _level_label("none", 0.0) == "clean"
    assert _level_label("noise", 0.004) == "σ=4 mm"
    assert _level_label("translation", 0.03) == "30 mm"
    assert _level_label("rotation", PI / 8) == "π/8"
    assert _level_label("rotation", 3 * PI / 8) == "3π/8"
    assert _level_label("yaw", PI) == "π"
    assert _level_label("rotation", 0.5) == "28.6°"
    assert _level_label("occlusion", 0.6) == "60% kept"
    assert _num(math.nan) == "–" and _num(0.0) == "0"
    assert _num(12.345) == "12.3" and _num(0.001234) == "1.23e-03" and _num(12345.0) == "1.23e+04"
