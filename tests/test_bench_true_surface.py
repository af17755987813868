"""The benchmarks' true surface (``benchmarks/_common.py: true_surface``, bench_real's and
bench_depth's): overlapping closed parts unioned into the outer
surface (closed forms on two boxes), a scan's single sheet kept as it is."""

from __future__ import annotations

import numpy as np
import trimesh
from shapespace.core.metrics import surface_distances

from tests._benchmarks import load_benchmark


def test_overlapping_parts_are_scored_by_their_outer_surface():
    """Two 10 cm cubes overlapping by half (a procedural object's parts, concatenated): the
    truth is the 15 x 10 x 10 cm box (area 0.08 m², the raw parts 0.12 m² with the faces
    inside), so the box itself scores 0 against it, and several mm against the raw parts."""
    a = trimesh.creation.box((0.1, 0.1, 0.1))
    b = trimesh.creation.box((0.1, 0.1, 0.1))
    b.apply_translation((0.05, 0.0, 0.0))
    raw = trimesh.util.concatenate([a, b])
    outer = trimesh.creation.box((0.15, 0.1, 0.1))
    outer.apply_translation((0.025, 0.0, 0.0))
    truth = load_benchmark("_common").true_surface(raw)
    assert truth.is_watertight
    np.testing.assert_allclose(truth.area, 0.08, rtol=1e-6)  # manifold3d works in float32
    assert surface_distances(truth, outer).rms < 1e-6
    assert surface_distances(raw, outer).true_to_completed_rms > 0.005


def test_a_single_sheet_scan_is_kept_as_it_is():
    """An open sheet (what a scan is: here a 5 cm half sphere): a repair would remesh and
    move it, so it is the truth as it is."""
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    sheet = trimesh.Trimesh(ball.vertices, ball.faces[ball.triangles_center[:, 2] > 0])
    assert load_benchmark("_common").true_surface(sheet) is sheet


def test_a_procedural_drill_is_scored_without_its_inner_faces():
    """A held-out procedural drill (seed 1000): its closed parts overlap, and the outer
    surface is one closed solid with a fifth of the parts' area (their faces inside the
    drill) gone — what the benchmarks' pages say."""
    from shapespace.core.data.categories import CATEGORIES

    drill = CATEGORIES["drill"]
    raw = drill.make_mesh(drill.sample_params(np.random.default_rng([1000, 1])))
    truth = load_benchmark("_common").true_surface(raw)
    assert truth.is_watertight and len(truth.split(only_watertight=False)) == 1
    assert 0.7 < truth.area / raw.area < 0.85
