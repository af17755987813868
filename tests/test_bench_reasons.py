"""The benchmarks' reason table (``benchmarks/_common.py: reason_kinds, reason_table``): every
reason the verdict writes is told apart by its words, and the table counts false alarms and
catches, alone and shared, by hand-counted rows."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from shapespace.core.fit.confidence import assess
from shapespace.core.perception.segmentation import Plane

from tests._benchmarks import load_benchmark

ROOT = Path(__file__).resolve().parents[1]


class _Fit:
    def __init__(self, completed, gap, quality, latent=(0.0,)):
        self.completed, self.energy_gap, self.fit_quality = completed, gap, quality
        self.scale, self.latent = 1.0, np.asarray(latent)


def test_every_reason_the_verdict_gives_has_its_kind():
    """A fit failing every check of ``assess`` at once gives one reason per check, each of
    its own kind (none ``other``); the two the depth path adds are matched by its words."""
    c = load_benchmark("_common")
    shape = np.random.default_rng(0).uniform(-0.05, 0.05, (400, 3)) + [0, 0, 0.2]
    table = Plane(np.array([0.0, 0.0, 1.0]), 0.0, 0.001)
    bad = assess(_Fit(shape, 0.01, 0.3, latent=(9.0,)), shape[:20], 0.05, free_space=0.5,
                 plane=table, latent_std=np.array([1.0]))
    kinds = [c.reason_kinds(r) for r in bad.reasons]
    assert [k for ks in kinds for k in ks] == [
        "energy gap", "fit quality", "coverage", "free space", "contact", "extrapolation"]
    source = (ROOT / "core" / "perception" / "depth.py").read_text()
    for kind in ("kept for standing", "box edge"):
        words = dict(c.REASON_KINDS)[kind]
        assert words in source, kind  # the depth path's own reasons still say these words
    assert c.reason_kinds("something new") == {"other"}
    assert c.reason_kinds("") == set()


def test_reason_table_counts_by_hand():
    c = load_benchmark("_common")
    gap = "another pose explains the view almost as well (energy gap 0.01 < 0.1)"
    cov = "the view shows only 12% of the shape: the rest is the model's guess"
    rows = [
        {"suspect": True, "reasons": gap, "wrong": False},
        {"suspect": True, "reasons": f"{gap} | {cov}", "wrong": False},
        {"suspect": True, "reasons": cov, "wrong": True},
        {"suspect": True, "reasons": f"{gap} | {cov}", "wrong": True},
        {"suspect": False, "reasons": "", "wrong": False},
    ]
    text = c.reason_table(rows, lambda r: r["wrong"])
    lines = {row.split("|")[1].strip(): [int(x) for x in row.split("|")[2:6]]
             for row in text.splitlines()[2:]}
    assert lines == {"energy gap": [2, 1, 1, 0], "coverage": [1, 0, 2, 1]}
