"""Paths: a run's folder given relative to the current folder is the same run as the same
folder given absolutely, everywhere a path crosses to a worker or is stored (on 2c54bda a
relative workdir packed empty models for the eval workers, and the stage hung)."""

import json
import shutil
from pathlib import Path

import pytest

from jpg import evaluate
from jpg.eval import episodes
from jpg.recipe import RECIPES_DIR, load_recipe
from jpg.sim.config import resolve_scene
from jpg.workdir import PROJECT_ROOT, SACRun, Workdir, from_env


def test_a_relative_workdir_is_made_absolute_once(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rel, ab = Workdir("runs/x"), Workdir(tmp_path / "runs" / "x")
    assert rel == ab and rel.root.is_absolute()
    assert rel.ae == ab.ae == tmp_path / "runs/x/ckpt/ae"
    assert rel.sac("ours") == ab.sac("ours") and rel.sac("ours").policy.is_absolute()
    assert SACRun.under("s") == SACRun.under(tmp_path / "s") and SACRun.under("s").ckpt == tmp_path / "s/ckpt"
    assert SACRun(Path("a"), Path("b"), Path("c")).root == tmp_path / "a"
    assert Workdir("runs/../runs/x") == ab  # folded, once
    monkeypatch.chdir(PROJECT_ROOT)
    assert rel.root == tmp_path / "runs/x"  # made at construction: a later chdir does not move it


def test_the_notebooks_workdir_is_taken_from_the_project_root(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # as a kernel in notebooks/ would be: not where runs/ is
    monkeypatch.delenv("JPG_WORKDIR", raising=False)
    assert from_env() == PROJECT_ROOT / "runs" / "default"
    monkeypatch.setenv("JPG_WORKDIR", "runs/mine")
    assert from_env() == PROJECT_ROOT / "runs" / "mine"
    monkeypatch.setenv("JPG_WORKDIR", str(tmp_path / "w"))
    assert from_env() == tmp_path / "w"


def test_recipes_and_scenes_relative_to_the_folder_or_to_the_project_root(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert load_recipe("train/smoke.toml").name == "smoke"  # none here: the project's
    (tmp_path / "train").mkdir()
    (tmp_path / "mine").mkdir()
    shutil.copy(PROJECT_ROOT / "envs" / "clutter11.toml", tmp_path / "mine" / "scene.toml")
    text = (RECIPES_DIR / "smoke.toml").read_text()
    text = text.replace('name = "smoke"', 'name = "here"').replace('"envs/clutter11.toml"', '"mine/scene.toml"')
    (tmp_path / "train" / "smoke.toml").write_text(text)
    recipe = load_recipe("train/smoke.toml")  # this folder's copy wins
    assert recipe.name == "here" and resolve_scene(recipe.collect.scene) == tmp_path / "mine" / "scene.toml"
    # what the eval workers get names the scene absolutely (they may run in another folder)
    assert Path(episodes.absolute_scene(recipe).collect.scene) == tmp_path / "mine" / "scene.toml"


@pytest.fixture
def two_copies(smoke_workdir, tmp_path):
    for name in ("a", "b"):
        shutil.copytree(smoke_workdir, tmp_path / name, ignore=shutil.ignore_patterns("data"))
    return tmp_path


def test_evaluate_on_a_relative_workdir_equals_the_absolute_one(two_copies, monkeypatch):
    monkeypatch.chdir(two_copies)
    args = ["--methods", "ours,direct", "--scenes", "1", "--tau", "0.9", "--no-progress"]
    assert evaluate.main(["--workdir", "a", *args, "--json", "a.json"]) == 0
    assert evaluate.main(["--workdir", str(two_copies / "b"), *args, "--json", "b.json"]) == 0
    a, b = (json.loads((two_copies / f"{x}.json").read_text()) for x in "ab")
    assert a == b and a["per_seed"][0]["methods"]["ours"]["episodes"] == 1


def test_weights_export_from_a_relative_workdir_equals_the_absolute_one(two_copies, monkeypatch):
    from jpg import weights

    monkeypatch.chdir(two_copies)
    assert weights.main(["export", "--workdir", "a", "--out", "out_a"]) == 0
    assert weights.main(["export", "--workdir", str(two_copies / "b"), "--out", str(two_copies / "out_b")]) == 0

    def files(root):
        return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}

    fa, fb = files(two_copies / "out_a"), files(two_copies / "out_b")
    assert "gsp" in {k.split("/")[0] for k in fa}
    ckpt_a = {k: v for k, v in fa.items() if not k.endswith("metadata.json")}  # metadata holds its save time
    assert ckpt_a == {k: v for k, v in fb.items() if not k.endswith("metadata.json")}


def test_weights_export_that_fails_leaves_the_old_weights_and_card(two_copies):
    """Without recipe.json the card cannot be written: on 2c54bda the export exited 2 with the
    GSP already replaced and CARD.md still describing the old one."""
    from jpg import weights

    out = two_copies / "out"
    assert weights.main(["export", "--workdir", str(two_copies / "a"), "--out", str(out)]) == 0

    def files(root):
        return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}

    before = files(out)
    (two_copies / "b" / "recipe.json").unlink()
    assert weights.main(["export", "--workdir", str(two_copies / "b"), "--out", str(out)]) == 2
    assert files(out) == before
