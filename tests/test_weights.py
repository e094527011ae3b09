"""jpg.weights: the shipped weights, their card, python -m jpg.weights export and latents."""

import json

import numpy as np
import pytest

import jpg


def test_exported_weights_predict_as_the_run_did(smoke_workdir, tmp_path, env):
    """python -m jpg.weights export: the encoder alone, the calibrated GSP and our policy,
    and the same P as the run's own checkpoints."""
    from jpg import ckpt, policy, weights

    assert weights.main(["export", "--workdir", str(smoke_workdir), "--out", str(tmp_path)]) == 0
    assert set(ckpt.restore(tmp_path / "ae")["params"]) == {"encoder"}  # no decoder, no head
    run, shipped = jpg.load_gsp(smoke_workdir), jpg.load_gsp(tmp_path)
    assert shipped.calibration == run.calibration and run.calibration["method"] == "temperature"
    for seed in (0, 1):
        obs, _ = env.reset(seed=seed)
        assert shipped(obs["rgb"], obs["depth"], obs["mask"]) == run(obs["rgb"], obs["depth"], obs["mask"])
    pol, actor = policy.load(tmp_path / "policy" / "ours")
    z = shipped.encode(obs["rgb"], obs["depth"], obs["mask"])
    a = pol.greedy(actor)(z, 0.3, obs["mask"], obs["depth"])
    assert a.shape == (3,) and np.all(np.abs(a) <= 1)
    card = (tmp_path / "CARD.md").read_text()
    assert "Table I" in card
    # the card says what the shipped policy reads (the smoke recipe's: heights and position)
    assert pol.heights is not None and pol.position
    grid = pol.heights.grid
    assert f"the push box's heights ({grid} x {grid}" in card and "where the target is in the view" in card
    assert "`greedy(actor)(z, p, mask, depth)`" in card
    assert weights.main(["export", "--workdir", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")]) == 2


def test_the_card_names_the_shipped_training_seed():
    from jpg.weights import _shipped_seed

    def seed(k, tcr):
        return {
            "training_seed": k,
            "methods": {"ours": {"tcr": tcr}},
            "paired": {"heuristic_gsp": {"diff": tcr - 0.8, "mcnemar_p": 0.04}},
        }

    tau = {"value": 0.8, "validation_scenes": 300, "sweep": [{"tau": 0.8, "per_seed_tcr": [0.86, 0.9]}]}
    both = {"per_seed": [seed(3, 0.5), seed(4, 0.883)], "training_seeds": [3, 4], "tau": tau}
    (line, _) = _shipped_seed(both)  # chosen on the validation scenes (seed 4's 90 %), never on the test table
    assert "training seed 4's, one of the 2" in line and "88.3%" in line and "+8.3 points" in line and "p 0.04" in line
    assert "highest validation TCR at tau 0.8 on 300 scenes (seed 3 86.0%, seed 4 90.0%)" in line
    flat = {**tau, "sweep": [{"tau": 0.8, "per_seed_tcr": [0.9, 0.9]}]}
    assert _shipped_seed({**both, "tau": flat})[0].count("training seed 3's") == 1  # a tie: the first
    assert _shipped_seed({**both, "per_seed": [seed(3, 0.883)]}) == []  # one seed: the table is its own
    assert _shipped_seed({**both, "per_seed": [seed(3, 0.5), {"training_seed": 4, "methods": {}}]}) == []  # no ours


def test_shipped_weights_load_without_a_path(env):
    from jpg import policy, weights

    pred = jpg.load_gsp()
    obs, _ = env.reset(seed=0)
    p = pred(obs["rgb"], obs["depth"], obs["mask"])
    assert 0.0 < p < 1.0 and pred.calibration["method"] == "temperature"
    pol, actor = policy.load(weights.POLICY)
    assert pol.uses_p and pol.latent_dim == pred.ae_cfg.latent_dim
    assert pol.heights is not None and pol.position  # the headline's pusher, as the card says
    a = policy.pusher()(obs)  # the observation's depth reaches the heights
    assert a.shape == (3,) and np.all(np.abs(a) <= 1)


def test_latents_written_from_a_data_set_are_the_encoders_in_float16(smoke_workdir, tmp_path, capsys):
    """python -m jpg.weights latents: every split of a data set through an encoder, stored
    as float16 beside the labels, seeds and splits; loaded back as float32."""
    from jpg import weights
    from jpg.stages import encode_splits

    out = tmp_path / "latents.npz"
    assert weights.write_latents(smoke_workdir / "data", out, ae_dir=smoke_workdir / "ckpt" / "ae") == out
    got, want = weights.latents(out), encode_splits(smoke_workdir, progress=False)
    for s in ("train", "val", "test"):
        np.testing.assert_array_equal(got[f"seed_{s}"], want[f"seed_{s}"])
        np.testing.assert_array_equal(got[f"y_{s}"], want[f"y_{s}"])
        assert got[f"z_{s}"].dtype == np.float32
        np.testing.assert_allclose(got[f"z_{s}"], want[f"z_{s}"], rtol=1e-3, atol=1e-3)  # float16's precision
    source = json.loads(str(np.load(out)["source"]))
    assert source["collect"]["num_attempts"] == 80 and len(source["ae_sha256"]) == 64
    assert weights.main(["latents", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "x.npz")]) == 2
    assert "error:" in capsys.readouterr().err and not (tmp_path / "x.npz").exists()
    np.savez(tmp_path / "bad.npz", z_train=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="lacks y_train"):
        weights.latents(tmp_path / "bad.npz")
