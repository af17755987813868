"""core.evaluation.paper and ``shapespace evaluate``: a tiny end-to-end run on a small model trained
here on generated mugs (CSV, summary, figures, the report redone, serial = parallel, the CLI),
and the facade's re-exports. The pieces have their own tests (test_metrics, test_experiments,
test_trials, test_report)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest
from shapespace.core.errors import InvalidInputError
from shapespace.core.evaluation.paper import (
    CSV_COLUMNS,
    SWEEPS,
    EvalParams,
    evaluate,
    rewrite_report,
)

from tests._eval_helpers import PI, TINY


def test_the_facade_re_exports_the_pieces():
    from shapespace.core import metrics
    from shapespace.core.evaluation import experiments, report
    from shapespace.core.evaluation import fits as trials
    from shapespace.core.evaluation import paper as evaluation

    for mod in (experiments, metrics, report, trials):
        for name in evaluation.__all__:
            if hasattr(mod, name) and not name.startswith("_"):
                assert getattr(evaluation, name) is getattr(mod, name), name
    assert all(hasattr(evaluation, n) for n in evaluation.__all__)


def test_bad_parameters_are_refused_before_any_work(tmp_path):
    with pytest.raises(InvalidInputError):
        evaluate(None, [tmp_path / "x.ply"], EvalParams(methods=("nope",)), tmp_path)
    with pytest.raises(InvalidInputError):
        evaluate(None, [tmp_path / "x.ply"], EvalParams(occlusion=(1.5,)), tmp_path)
    with pytest.raises(InvalidInputError):
        evaluate(None, [], EvalParams(), tmp_path)


# ------------------------------------------------------------------------- end to end (tiny)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A small mug model (M = 120) trained on 4 generated mugs, and 2 held-out test mugs."""
    from shapespace.core.data.categories import generate
    from shapespace.core.data.grasps import read_grasp_file
    from shapespace.core.data.io import load_mesh
    from shapespace.core.data.sampling import full_view
    from shapespace.core.space import TrainParams, save_model, train

    root = tmp_path_factory.mktemp("tiny")
    train_paths = generate("mug", 4, 0, root / "train")
    clouds = {p.stem: full_view(load_mesh(p), n_points=300) for p in train_paths}
    _, grasps = read_grasp_file(train_paths[0].with_name(train_paths[0].stem + ".grasps.json"))
    model = train(
        clouds,
        TrainParams(points=120, canonical=train_paths[0].stem, workers=1, max_iterations=60,
                    selection_points=60, selection_iterations=10),
        name="tiny-mug", category="mug", progress=False, grasps=grasps,
    )
    save_model(model, root / "model")
    test_paths = generate("mug", 2, 1000, root / "test", start=1)
    return model, root / "model", test_paths


def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        r = csv.DictReader(f)
        assert tuple(r.fieldnames) == CSV_COLUMNS
        return list(r)


def _small_params(**kw) -> EvalParams:
    base = dict(
        TINY,
        methods=("cls", "cls-paper", "cls-so3", "cpd", "cpd+rigid"),
        translation=(0.03,),
        rotation=(PI / 8,),
        cpd_max_iterations=30,
        workers=1,
    )
    base.update(kw)
    return EvalParams(**base)


def test_tiny_run_writes_csv_summary_and_figures(tiny, tmp_path):
    from shapespace.core.fit.inference import InferenceParams

    model, _, test_paths = tiny
    params = _small_params(
        inference=InferenceParams(starts=2, max_iterations=20, model_points=80, fit_points=100,
                                  coarse_points=50, start_iterations=5)
    )
    rep = evaluate(model, test_paths, params, tmp_path / "rep")
    rows = _read_csv(rep.csv_path)
    n_cond = 1 + sum(len(params.levels(s)) for s in SWEEPS)
    assert len(rows) == len(test_paths) * 2 * n_cond * len(params.methods)
    assert {r["method"] for r in rows} == set(params.methods)
    assert {r["view"] for r in rows} == {"full", "partial_0"}
    assert {r["perturbation"] for r in rows} == {"none", *SWEEPS}
    assert not [r["failed"] for r in rows if r["failed"]]
    for r in rows:
        err, ch = float(r["error"]), float(r["chamfer"])
        assert 0 <= err < 1e-2 and ch >= err  # Chamfer contains the directed error
        assert float(r["rms_mm"]) == pytest.approx(1000 * math.sqrt(err))
        assert float(r["seconds"]) > 0
        # generated mugs carry ground-truth grasps, and so does the model: both methods
        assert 0 <= float(r["grasp_position_mm"]) < 200
        assert 0 <= float(r["grasp_orientation_deg"]) <= 180
        assert 0 <= float(r["grasp_final_mm"]) < 200
    text = rep.summary_path.read_text()
    assert "## Headline" in text and "| partial | clean |" in text and "CLS/CPD" in text
    assert "Reference without shape adaptation" in text
    assert "Sampling floor" in text and "keep their quality" in text
    assert [p.name for p in rep.figures] == ["fig7_sweeps.png", "beyond_occlusion_yaw.png"]
    for p in rep.figures:
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    # the report can be redone from fits.csv + run.json alone, to the same text
    (tmp_path / "rep" / "summary.md").unlink()
    again = rewrite_report(tmp_path / "rep")
    assert again.summary_path.read_text() == text
    assert len(again.rows) == len(rows)
    with pytest.raises(InvalidInputError):
        rewrite_report(tmp_path)


def test_parallel_run_repeats_the_serial_one(tiny, tmp_path):
    """Same seed: the same numbers (except seconds), whether 1 or 2 worker processes."""
    model, _, test_paths = tiny
    kw = dict(methods=("cls", "cpd"), partial_views=1, full_view=False, noise=(), occlusion=(),
              yaw=(), instances=1)
    a = evaluate(model, test_paths, _small_params(**kw), tmp_path / "a")
    b = evaluate(model, test_paths, _small_params(workers=2, **kw), tmp_path / "b")
    ra, rb = _read_csv(a.csv_path), _read_csv(b.csv_path)
    assert len(ra) == len(rb) == 1 * 1 * 3 * 2
    for x, y in zip(ra, rb, strict=True):
        for c in CSV_COLUMNS:
            if c != "seconds":
                assert x[c] == y[c], c


def test_cli_quick_on_a_model_folder(tiny, tmp_path, capsys):
    from shapespace.app.cli import main

    _, folder, test_paths = tiny
    out = tmp_path / "cli"
    rc = main(["evaluate", str(folder), str(test_paths[0].parent), "--out", str(out), "--quick",
               "--workers", "1", "--no-progress", "--methods", "cls", "cpd"])
    assert rc == 0
    rows = _read_csv(out / "fits.csv")
    assert len(rows) == 1 * 3 * 7 * 2  # 1 instance, full + 2 partial, 7 conditions, 2 methods
    assert (out / "summary.md").stat().st_size > 0
    assert "fits" in capsys.readouterr().out
    # unknown model names and bad methods are clear errors (exit 2), not crashes
    assert main(["evaluate", "no-such-model", str(tmp_path), "--out", str(out)]) == 2
    assert main(["evaluate", str(folder), str(test_paths[0].parent), "--out", str(out),
                 "--quick", "--methods", "bogus"]) == 2
