"""User data outside the repo: the shipped models stay read-only; grasp edits and
trained models go to the user's models folder (platformdirs, ``--models``, or
``SHAPESPACE_MODELS``), which overlays the shipped ones; model info says which copy it is."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from shapespace.app.api import create_app
from shapespace.app.service import Service
from shapespace.app.service.user_data import copy_model_folder, user_models_dir
from shapespace.core.errors import ConflictError

from tests._service_models import GRASPS


def tree_hashes(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*")) if p.is_file()
    }


@pytest.fixture
def shipped(trained_dir: Path, tmp_path: Path) -> Path:
    """A stand-in for the shipped models folder (the blob model), read-only on disk."""
    d = tmp_path / "shipped"
    shutil.copytree(trained_dir, d)
    for p in d.rglob("*"):
        p.chmod(0o555 if p.is_dir() else 0o444)
    d.chmod(0o555)
    yield d
    for p in [d, *d.rglob("*")]:
        p.chmod(0o755)


@pytest.fixture
def home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    h = tmp_path / "home"
    monkeypatch.setenv("HOME", str(h))
    monkeypatch.setenv("XDG_DATA_HOME", str(h / ".local" / "share"))
    monkeypatch.delenv("SHAPESPACE_MODELS", raising=False)
    return h


def test_the_user_folder_comes_from_platformdirs_or_the_environment(home, monkeypatch):
    assert user_models_dir() == home / ".local" / "share" / "shapespace" / "models"
    monkeypatch.setenv("SHAPESPACE_MODELS", str(home / "mine"))
    assert user_models_dir() == home / "mine"


def test_a_grasp_save_through_the_api_leaves_the_shipped_models_unchanged(
        shipped: Path, home: Path) -> None:
    before = tree_hashes(shipped)
    user = user_models_dir()
    with TestClient(create_app(shipped_dir=shipped)) as c:  # default: the user's folder
        info = c.get("/models/blob").json()
        assert info["source"] == "shipped" and info["folder"] == str(shipped / "blob")
        assert c.get("/models").json()[0]["source"] == "shipped"
        assert not user.exists()  # reading makes nothing
        version = c.get("/models/blob/grasps").json()["version"]
        r = c.put("/models/blob/grasps", json={"version": version, "grasps": GRASPS})
        assert r.status_code == 200, r.text
        # the save's answer says where it went: the user copy it made
        assert r.json() == {"version": version + 1, "source": "user",
                            "folder": str(user / "blob")}
        info = c.get("/models/blob").json()
        assert info["source"] == "user" and info["folder"] == str(user / "blob")
        assert c.get("/models/blob/grasps").json()["grasps"][0]["name"] == "side"
        # fits use the user copy's grasps
        shape = c.post("/models/blob/shape", json={"latent": [0.0] * info["q"]}).json()
        assert [g["name"] for g in shape["grasps"]] == ["side"]
    assert tree_hashes(shipped) == before
    # the copy is the whole model (arrays and card as shipped) with the new grasps
    copied = tree_hashes(user)
    assert {k: v for k, v in copied.items() if not k.endswith("grasps.json")} == {
        k: v for k, v in before.items() if not k.endswith("grasps.json")}
    assert copied["blob/grasps.json"] != before.get("blob/grasps.json")
    assert not list(user.glob(".*"))  # no temporary folder left
    assert (user / "blob" / "arrays.npz").stat().st_mode & 0o200  # writable, not 0444
    # the next load shows the user copy
    with TestClient(create_app(shipped_dir=shipped)) as c:
        info = c.get("/models/blob").json()
        assert info["source"] == "user" and info["folder"] == str(user / "blob")
        assert c.get("/models/blob/grasps").json()["version"] == version + 1
        assert [m["name"] for m in c.get("/models").json()] == ["blob"]


def test_a_user_model_of_the_same_name_wins_and_models_dir_overrides(
        shipped: Path, tmp_path: Path, trained_dir: Path, home: Path) -> None:
    mine = tmp_path / "mine"
    shutil.copytree(trained_dir, mine)
    with Service(mine, shipped_dir=shipped) as svc:
        assert svc.model_info("blob")["source"] == "user"
        assert svc.model_info("blob")["folder"] == str(mine / "blob")
    with Service(tmp_path / "empty", shipped_dir=shipped) as svc:
        assert svc.model_names() == ["blob"] and svc.model_info("blob")["source"] == "shipped"


def test_a_broken_user_folder_of_that_name_is_never_overwritten(
        shipped: Path, tmp_path: Path) -> None:
    user = tmp_path / "user"
    (user / "blob").mkdir(parents=True)
    (user / "blob" / "model.json").write_text("{broken")
    with Service(user, shipped_dir=shipped) as svc:
        assert svc.model_info("blob")["source"] == "shipped"  # the broken copy did not load
        with pytest.raises(ConflictError):
            svc.put_grasps("blob", GRASPS, svc.get_grasps("blob")[0])
        assert svc.model_info("blob")["source"] == "shipped"
    assert (user / "blob" / "model.json").read_text() == "{broken"
    with pytest.raises(ConflictError):
        copy_model_folder(shipped / "blob", user)


def test_the_cli_resolves_a_user_model_before_the_shipped_one(
        tmp_path: Path, trained_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from shapespace.app.cli import resolve_model
    from shapespace.core.errors import NotFoundError

    monkeypatch.setenv("SHAPESPACE_MODELS", str(tmp_path / "mine"))
    shutil.copytree(trained_dir, tmp_path / "mine")
    assert resolve_model("blob") == tmp_path / "mine" / "blob"
    with pytest.raises(NotFoundError):
        resolve_model("blob\n")  # fullmatch: a trailing newline is not a name
    with pytest.raises(NotFoundError):
        resolve_model("nope")
