"""Tests of core/space/store.py: model folders (round trip, refusal of broken ones), the card,
and shipped models by name."""

from __future__ import annotations

import hashlib
import json
import stat
import zipfile
from pathlib import Path

import numpy as np
import pytest
from shapespace.core.errors import ModelFormatError, NotFoundError
from shapespace.core.space import model as space
from shapespace.core.space import store as model_store

from tests.core.space.test_model import synthetic_model

ROOT = Path(__file__).resolve().parents[3]

# ---------------------------------------------------------------------------------------------
# Model folders


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_model_round_trip(rng, tmp_path):
    model, _ = synthetic_model(rng)
    folder = model_store.save_model(model, tmp_path / "synth")
    assert sorted(p.name for p in folder.iterdir()) == ["arrays.npz", "grasps.json", "model.json"]
    loaded = model_store.load_model(folder)
    for key in ("canonical", "center", "weights_mean", "weights_std", "components",
                "explained_variance", "latent_std", "training_latents"):
        np.testing.assert_array_equal(getattr(loaded, key), getattr(model, key))
    np.testing.assert_allclose(loaded.basis0, model.basis0, atol=1e-14)
    np.testing.assert_allclose(loaded.basis, model.basis, atol=1e-14)
    assert (loaded.scale, loaded.beta, loaded.lam) == (model.scale, model.beta, model.lam)
    assert loaded.instances == model.instances and loaded.q == model.q
    assert loaded.name == "synth" and loaded.category == "test"
    assert loaded.card["units"] == "m" and loaded.card["q"] == model.q
    assert loaded.grasps[0].name == "handle"
    np.testing.assert_allclose(loaded.grasps[0].poses[0].position, [0.1, -0.2, 0.09])
    assert json.loads((folder / "grasps.json").read_text())["version"] == 1
    x = space.sample_latents(model, rng, 1)[0]
    np.testing.assert_allclose(space.deform(loaded, x), space.deform(model, x), atol=1e-14)
    # Byte-identical on a rewrite (no timestamps inside the npz), and overwriting works.
    first = _sha(folder / "arrays.npz")
    model_store.save_model(loaded, folder)
    assert _sha(folder / "arrays.npz") == first
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp leftovers
    with np.load(folder / "arrays.npz", allow_pickle=False) as npz:
        assert all(npz[k].dtype == np.float64 for k in npz.files)
    # Same grasps keep their version; changed grasps get the next one.
    assert json.loads((folder / "grasps.json").read_text())["version"] == 1
    model_store.save_model(loaded, folder, grasps=())
    assert json.loads((folder / "grasps.json").read_text()) == {"version": 2, "grasps": []}
    assert model_store.load_model(folder).grasps == ()


def _broken(tmp_path: Path, model: space.ShapeModel, how: str) -> Path:
    folder = model_store.save_model(model, tmp_path / how)
    arrays = folder / "arrays.npz"
    card_path = folder / "model.json"
    card = json.loads(card_path.read_text())
    if how == "no_card":
        card_path.unlink()
    elif how == "garbage_card":
        card_path.write_text("{not json")
    elif how == "card_list":
        card_path.write_text("[1, 2]")
    elif how == "foreign_card":
        card_path.write_text(json.dumps({"hello": "world"}))
    elif how == "wrong_version":
        card["format_version"] = 99
        card_path.write_text(json.dumps(card))
    elif how == "bad_beta":
        card["parameters"]["beta"] = "wide"
        card_path.write_text(json.dumps(card))
    elif how == "duplicate_instances":
        card["instances"][1] = card["instances"][0]
        card_path.write_text(json.dumps(card))
    elif how == "instances_mismatch":
        card["instances"] = card["instances"][:-1]
        card_path.write_text(json.dumps(card))
    elif how == "no_arrays":
        arrays.unlink()
    elif how == "truncated_arrays":
        data = arrays.read_bytes()
        arrays.write_bytes(data[: len(data) // 2])
    elif how == "garbage_arrays":
        arrays.write_bytes(b"this is not a zip file at all")
    else:
        with np.load(arrays, allow_pickle=False) as npz:
            content = {k: npz[k] for k in npz.files}
        if how == "missing_array":
            del content["components"]
        elif how == "shape_mismatch":
            content["weights_mean"] = content["weights_mean"][:-1]
        elif how == "wrong_dtype":
            content["components"] = content["components"].astype(np.float32)
        elif how == "nan":
            content["latent_std"] = content["latent_std"].copy()
            content["latent_std"][0] = np.nan
        elif how == "object_array":
            content["canonical"] = np.array([object()], dtype=object)
        with zipfile.ZipFile(arrays, "w") as zf:
            for k, v in content.items():
                with zf.open(f"{k}.npy", "w") as f:
                    np.lib.format.write_array(f, v, allow_pickle=True)
    if how == "bad_grasps":
        (folder / "grasps.json").write_text('{"version": 1, "grasps": [{"name": 5}]}')
    return folder


@pytest.mark.parametrize(
    "how",
    ["no_card", "garbage_card", "card_list", "foreign_card", "wrong_version", "bad_beta",
     "instances_mismatch", "duplicate_instances", "no_arrays", "truncated_arrays",
     "garbage_arrays", "missing_array", "shape_mismatch", "wrong_dtype", "nan", "object_array",
     "bad_grasps"],
)
def test_broken_model_folders_are_refused(rng, tmp_path, how):
    model, _ = synthetic_model(rng)
    folder = _broken(tmp_path, model, how)
    with pytest.raises(ModelFormatError):
        model_store.load_model(folder)


def test_missing_folder_is_refused(tmp_path):
    with pytest.raises(ModelFormatError):
        model_store.load_model(tmp_path / "absent")
    (tmp_path / "file").write_text("x")
    with pytest.raises(ModelFormatError):
        model_store.load_model(tmp_path / "file")


def test_model_files_are_readable_by_everyone(rng, tmp_path):
    folder = model_store.save_model(synthetic_model(rng)[0], tmp_path / "synth")
    assert stat.S_IMODE(folder.stat().st_mode) == 0o755
    for p in folder.iterdir():
        assert stat.S_IMODE(p.stat().st_mode) == 0o644, p.name


# ---------------------------------------------------------------------------------------------
# Shipped models by name


def test_shipped_models_folder_is_the_repositorys_models():
    assert model_store.SHIPPED_MODELS_DIR == (ROOT / "models").resolve()
    shipped = model_store.shipped_models()
    assert {"mug", "drill"} <= set(shipped)
    assert model_store.shipped_model_dir("mug") == model_store.SHIPPED_MODELS_DIR / "mug"


def test_load_model_by_shipped_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no folder called "mug" here: the name is looked up
    by_name = model_store.load_model("mug")
    by_path = model_store.load_model(ROOT / "models" / "mug")
    assert by_name.name == "mug" and by_name.category == "mug"
    for key in ("canonical", "components", "training_latents"):
        np.testing.assert_array_equal(getattr(by_name, key), getattr(by_path, key))
    assert by_name.card == by_path.card
    assert model_store.load_model(Path("drill")).name == "drill"


def test_unknown_model_name_names_the_shipped_ones(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(NotFoundError) as err:
        model_store.load_model("teapot")
    assert "teapot" in str(err.value) and "drill" in str(err.value) and "mug" in str(err.value)
    with pytest.raises(NotFoundError):
        model_store.shipped_model_dir("teapot")
    # Not a bare name (a path that does not exist): still "not a model folder".
    with pytest.raises(ModelFormatError):
        model_store.load_model("no/such/folder")
    with pytest.raises(ModelFormatError):
        model_store.load_model("../mug")


def test_an_existing_folder_wins_over_a_shipped_name(rng, tmp_path, monkeypatch):
    model, _ = synthetic_model(rng)
    model_store.save_model(model, tmp_path / "mug")
    monkeypatch.chdir(tmp_path)
    assert model_store.load_model("mug").name == "synth"
