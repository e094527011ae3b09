"""jpg.stages: the stages, the clock of a resumed stage, the code version it records."""

import json
import shutil
import time

import jax
import numpy as np
import pytest

from jpg import ckpt, stages, train


def test_interrupted_ae_resumes_to_the_same_result(smoke_workdir, tmp_path, monkeypatch):
    recipe = train.load_recipe("train/smoke.toml")
    work = tmp_path / "w"
    shutil.copytree(smoke_workdir / "data", work / "data")
    real_save = ckpt.save

    def save_then_stop(directory, step, tree, metadata=None, keep=3):
        out = real_save(directory, step, tree, metadata, keep)
        if str(directory).endswith("ae_train") and step == 0:
            raise KeyboardInterrupt
        return out

    monkeypatch.setattr(ckpt, "save", save_then_stop)
    with pytest.raises(KeyboardInterrupt):
        stages.stage_ae(recipe, work, progress=False)
    monkeypatch.setattr(ckpt, "save", real_save)
    assert ckpt.latest_step(work / "ckpt" / "ae_train") == 0 and ckpt.latest_step(work / "ckpt" / "ae") is None
    stages.stage_ae(recipe, work, progress=False)
    a = ckpt.restore(work / "ckpt" / "ae")
    b = ckpt.restore(smoke_workdir / "ckpt" / "ae")
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb) and all(np.array_equal(x, y) for x, y in zip(la, lb))


def test_stage_clock_adds_up_the_processes_of_a_resumed_stage(tmp_path, smoke_workdir):
    path = tmp_path / "stages" / "ae.clock.json"
    with stages.StageClock(path, every=0.05) as first:
        for _ in range(200):  # the thread rewrites the file while the stage runs
            time.sleep(0.05)
            mid = json.loads(path.read_text())
            if mid["wall_seconds"] >= 0.1:
                break
    assert first.processes == 1 and 0.1 <= mid["wall_seconds"] <= first.total()
    with stages.StageClock(path):  # the stage resumed in a new process
        time.sleep(0.1)
    saved = json.loads(path.read_text())
    assert saved["processes"] == 2 and saved["wall_seconds"] >= first.total() + 0.1
    for stage in stages.STAGES:  # every finished stage of a run reports its clock
        report = json.loads((smoke_workdir / "stages" / f"{stage}.json").read_text())
        assert report["processes"] == 1 and report["wall_seconds"] >= report.get("seconds", 0) > 0
        assert not (smoke_workdir / "stages" / f"{stage}.clock.json").exists()  # the report holds it
        assert report["code"] == [stages.code_version()]  # the sources that ran it


def test_a_stage_resumed_with_other_code_says_so(tmp_path, capsys):
    path = tmp_path / "stages" / "sac.clock.json"
    with stages.StageClock(path, code="aaaa"):
        pass
    with stages.StageClock(path, code="aaaa"):  # the same code: quiet
        pass
    assert "warning" not in capsys.readouterr().err
    with stages.StageClock(path, code="bbbb") as clock:
        pass
    err = capsys.readouterr().err
    assert "sac resumes with other code (jpg sources bbbb, before aaaa)" in err
    assert clock.codes == ["aaaa", "bbbb"] and json.loads(path.read_text())["codes"] == ["aaaa", "bbbb"]
    assert len(stages.code_version()) == 16 and stages.code_version() == stages.code_version()


def test_the_policies_standardisation_needs_only_the_small_norm_file(smoke_workdir, tmp_path):
    """The gsp stage writes the training latents' mean and std beside the latents: a workdir
    carried without gsp/latents.npz (15 MB at the paper's scale) standardises the SAC's input
    with the same bits; with neither file, the error names both."""
    from jpg.workdir import Workdir

    base = Workdir(smoke_workdir)
    assert base.latent_norm.is_file()
    want = stages._latent_norm(base)
    z = np.load(base.latents)["z_train"]
    np.testing.assert_array_equal(want[0], z.mean(axis=0).astype(np.float32))
    wd = Workdir(tmp_path / "w")
    wd.latent_norm.parent.mkdir(parents=True)
    shutil.copy2(base.latent_norm, wd.latent_norm)
    for a, b in zip(stages._latent_norm(wd), want, strict=True):
        assert a.dtype == np.float32
        np.testing.assert_array_equal(a, b)
    wd.latent_norm.unlink()
    shutil.copy2(base.latents, wd.latents)  # a workdir from before the norm file: computed from the latents
    for a, b in zip(stages._latent_norm(wd), want, strict=True):
        np.testing.assert_array_equal(a, b)
    wd.latents.unlink()
    with pytest.raises(FileNotFoundError, match="neither latents.npz nor latent_norm.npz"):
        stages._latent_norm(wd)


def test_encode_splits_shows_its_progress_when_asked(smoke_workdir, capfd):
    from jpg import data

    lat = stages.encode_splits(smoke_workdir, progress=True, batch=16)
    err = capfd.readouterr().err
    assert all(f"gsp: encode {s}" in err for s in ("train", "val", "test"))
    for s in ("train", "val", "test"):
        assert len(lat[f"z_{s}"]) == len(lat[f"y_{s}"]) == len(data.load(smoke_workdir / "data", s)["label"])
