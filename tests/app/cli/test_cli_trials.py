"""``shapespace trials``: end to end on a tiny set, and bad options rejected with status 2."""

from __future__ import annotations

import pytest
from shapespace.app.cli import main
from shapespace.core.data.categories import generate
from shapespace.core.evaluation.grasp_report import rows_from_csv
from shapespace.core.evaluation.grasp_trials import GRASP_METHODS

TINY = ["--views", "1", "--conditions", "none:0", "--workers", "1", "--no-progress"]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("hulls"))


def test_trials_runs_end_to_end(tmp_path, cache, capsys):
    out = tmp_path / "report"
    code = main(["trials", "drill", "--out", str(out), "--quick", *TINY, "--cache-dir", cache])
    assert code == 0
    printed = capsys.readouterr().out
    assert f"{len(GRASP_METHODS)} trials" in printed and "trials.csv" in printed
    rows = rows_from_csv((out / "trials.csv").read_text())
    assert [r["method"] for r in rows] == list(GRASP_METHODS)  # the drill has one grasp
    assert {r["instance"] for r in rows} == {"drill_001"}  # held-out seed, index >= 1
    truth = next(r for r in rows if r["method"] == "truth")
    assert truth["success"] == 1 and truth["lifted"] >= 0.10
    for name in ("timings.csv", "run.json", "summary.md", "success.png"):
        assert (out / name).stat().st_size > 0


def test_trials_on_a_test_folder_with_some_methods(tmp_path, cache, capsys):
    meshes = tmp_path / "meshes"
    generate("drill", 1, 1000, meshes, start=0)  # the canonical instance: left out
    generate("drill", 1, 1000, meshes, start=2)
    out = tmp_path / "report"
    code = main(["trials", "drill", "--out", str(out), "--test-dir", str(meshes),
                 "--methods", "truth", "cls", "--no-shake", *TINY, "--cache-dir", cache])
    assert code == 0
    rows = rows_from_csv((out / "trials.csv").read_text())
    assert [(r["instance"], r["method"]) for r in rows] == [("drill_002", "truth"),
                                                            ("drill_002", "cls")]
    assert '"shake": false' in (out / "run.json").read_text()


def test_real_meshes_join_the_procedural_instances(tmp_path, cache, capsys):
    meshes = tmp_path / "meshes"
    generate("drill", 1, 1000, meshes, start=3)  # with its drill_003.grasps.json
    mesh = meshes / "drill_003.ply"
    out = tmp_path / "report"
    code = main(["trials", "drill", "--out", str(out), "--instances", "1", "--real-mesh",
                 str(mesh), "--methods", "truth", "--no-shake", *TINY, "--cache-dir", cache])
    assert code == 0
    rows = rows_from_csv((out / "trials.csv").read_text())
    assert [r["instance"] for r in rows] == ["drill_001", "drill_003"]
    assert all(r["success"] == 1 for r in rows)


def test_a_real_mesh_without_grasps_is_a_clear_error(tmp_path, capsys):
    import trimesh

    path = tmp_path / "scan.ply"
    trimesh.creation.box((0.05, 0.05, 0.1)).export(path)
    code = main(["trials", "drill", "--out", str(tmp_path / "r"), "--real-mesh", str(path),
                 *TINY])
    assert code == 2
    assert "scan.grasps.json" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    "argv",
    [
        ["--views", "0"],
        ["--views", "x"],
        ["--instances", "-1"],
        ["--methods", "magic"],
        ["--conditions", "noise:abc"],
        ["--workers", "0"],
        ["--bogus"],
        ["--quick", "surplus"],
    ],
)
def test_bad_options_exit_2_before_running(argv, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["trials", "drill", "--out", str(tmp_path / "r"), *argv])
    assert exc.value.code == 2
    assert "shapespace trials: error" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--conditions", "wobble:1"], "wobble"),
        (["--conditions", "occlusion:2"], "occlusion"),
        (["--views", "7"], "partial_views"),
    ],
)
def test_bad_values_are_clear_errors(argv, message, tmp_path, capsys):
    code = main(["trials", "drill", "--out", str(tmp_path / "r"), *argv])
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("shapespace trials: error:") and message in err
    assert not (tmp_path / "r").exists()


def test_missing_model_and_out(tmp_path, capsys):
    assert main(["trials", "no-such-model", "--out", str(tmp_path / "r")]) == 2
    assert "no-such-model" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["trials", "drill"])
    assert exc.value.code == 2
    assert "--out" in capsys.readouterr().err


def test_version_still_works(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["-V"])
    assert exc.value.code == 0 and capsys.readouterr().out.startswith("shapespace ")
