"""``python -m jpg.ablation``: variants of [ae] on a finished run's data, compared on validation."""

import json

import numpy as np
import pytest

from jpg import ablation, ckpt
from jpg.config import ConfigError
from jpg.workdir import Workdir


def test_parse_variant_names_what_is_wrong():
    assert ablation.parse_variant("no_aux") == ("no_aux", {"aux_gsp_weight": 0.0})
    assert ablation.parse_variant("z:aux_gsp_weight=1.5,align_to_target=false") == (
        "z",
        {"aux_gsp_weight": 1.5, "align_to_target": False},
    )
    with pytest.raises(ValueError, match="unknown variant 'nope'"):
        ablation.parse_variant("nope")
    with pytest.raises(ValueError, match="not key=value"):
        ablation.parse_variant("z:aux_gsp_weight")
    with pytest.raises(ValueError, match="not a TOML scalar"):
        ablation.parse_variant("z:aux_gsp_weight=[1,")


def test_a_variant_with_an_unknown_or_bad_option_fails_before_any_work(smoke_workdir, tmp_path):
    base = json.loads(Workdir(smoke_workdir).recipe.read_text())
    with pytest.raises(ConfigError, match="no_such_key"):
        ablation.variant_recipe(base, "z", {"no_such_key": 1})
    with pytest.raises(ConfigError, match="aux_gsp_weight"):
        ablation.variant_recipe(base, "z", {"aux_gsp_weight": -1.0})
    assert ablation.main(["--base", str(smoke_workdir), "--out", str(tmp_path), "--variant", "z:epochs=0"]) == 2
    assert not any(tmp_path.iterdir())  # refused before any variant's workdir was made


def test_ablation_reuses_the_data_reproduces_the_base_and_compares_on_validation(smoke_workdir, tmp_path):
    out = tmp_path / "abl"
    variants = [("recipe", {}), ("no_aux", {"aux_gsp_weight": 0.0})]
    res = ablation.run(smoke_workdir, out, variants, progress=False)
    base, same = Workdir(smoke_workdir), Workdir(out / "recipe")
    # the data are the base run's, not collected again
    assert sorted(f.name for f in same.data.iterdir()) == sorted(f.name for f in base.data.iterdir())
    assert json.loads(same.stage_done("collect").read_text()) == json.loads(base.stage_done("collect").read_text())
    # the variant without changes retrains the base's autoencoder bit for bit (the same seeds)
    a, b = _leaves(ckpt.restore(base.ae)), _leaves(ckpt.restore(same.ae))
    assert len(a) == len(b) > 0
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    # the other variant really trained with its option
    changed = json.loads(Workdir(out / "no_aux").recipe.read_text())["ae"]
    assert changed["aux_gsp_weight"] == 0.0 and changed["align_to_target"] is True
    row = res["variants"]["no_aux"]
    assert row["ae"] == {"align_to_target": True, "aux_gsp_weight": 0.0}
    d = row["vs_recipe"]
    assert d["ci"][0] <= d["diff"] <= d["ci"][1] and d["n"] == res["validation_attempts"]
    assert res["validation_attempts"] == len(np.load(base.latents)["y_val"])
    assert d["diff"] == pytest.approx(row["val_auc_cross_fitted"] - res["variants"]["recipe"]["val_auc_cross_fitted"])
    assert "vs_recipe" not in res["variants"]["recipe"]
    assert json.loads((out / "ablation.json").read_text())["variants"].keys() == {"recipe", "no_aux"}
    assert "| no_aux |" in (out / "ablation.md").read_text() and (out / "ablation.png").stat().st_size > 0
    # run again: every variant's stages are finished, so the same figures come back without training;
    # under another name, beside the first report
    again = ablation.run(smoke_workdir, out, variants[::-1], progress=False, name="reversed")
    assert again["reference"] == "no_aux" and (out / "reversed.md").is_file() and (out / "ablation.md").is_file()
    back = again["variants"]["recipe"]["vs_no_aux"]
    assert back["diff"] == pytest.approx(-d["diff"]) and back["n"] == d["n"]
    with pytest.raises(ValueError, match="plain file name"):
        ablation.run(smoke_workdir, out, variants, progress=False, name="../x")


def _leaves(tree):
    import jax

    return jax.tree_util.tree_leaves(tree)


def test_linking_interrupted_after_the_data_finishes_the_collect_stage_on_the_next_run(smoke_workdir, tmp_path):
    base, dst = Workdir(smoke_workdir), Workdir(tmp_path / "v")
    ablation.link_data(base, dst)
    dst.stage_done("collect").unlink()  # as if stopped between the data's rename and the stage record
    ablation.link_data(base, dst)
    assert dst.stage_done("collect").read_bytes() == base.stage_done("collect").read_bytes()
    assert sorted(f.name for f in dst.data.iterdir()) == sorted(f.name for f in base.data.iterdir())
    with pytest.raises(FileNotFoundError, match="collect stage has not finished"):
        ablation.link_data(Workdir(tmp_path / "empty"), Workdir(tmp_path / "w"))
