import numpy as np

from jpg import gsp, metrics


def _toy(n, seed):
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(n, 16)).astype(np.float32)
    logit = 3 * z[:, 0] - 2 * z[:, 1] * z[:, 2]  # not linearly separable
    y = (rng.random(n) < 1 / (1 + np.exp(-logit))).astype(np.float32)
    return z, y


def test_gsp_learns_a_nonlinear_rule_and_stops_early(tmp_path):
    zt, yt = _toy(3000, 0)
    zv, yv = _toy(800, 1)
    cfg = gsp.GSPConfig(hidden=(64, 64), epochs=200, patience=8, batch_size=128)
    params, hist = gsp.train(cfg, zt, yt, zv, yv, progress=False)
    predict = gsp.make_predict(gsp.make_model(cfg))
    zs, ys = _toy(2000, 2)
    auc = float(metrics.auc_roc(ys, predict(params, zs)))
    # the Bayes-optimal AUC of this toy is about 0.87; a linear model gets about 0.79
    assert auc > 0.83
    assert len(hist["val_auc"]) < 200  # early stopping ended it
    assert hist["best_epoch"] == int(np.argmax(hist["val_auc"]))
    gsp.plot_curves(hist, tmp_path / "curve.png")
    assert (tmp_path / "curve.png").stat().st_size > 1000


def test_same_seed_same_params():
    zt, yt = _toy(600, 0)
    cfg = gsp.GSPConfig(hidden=(16,), epochs=3, patience=3, batch_size=64)
    a, _ = gsp.train(cfg, zt, yt, zt, yt, progress=False)
    b, _ = gsp.train(cfg, zt, yt, zt, yt, progress=False)
    import jax

    assert all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def test_a_loss_that_turns_nan_stops_training_with_the_reason():
    import pytest

    zt, yt = _toy(600, 0)
    zt[5, 3] = np.nan  # one broken latent makes every gradient NaN
    cfg = gsp.GSPConfig(hidden=(16,), epochs=3, patience=3, batch_size=64)
    with pytest.raises(FloatingPointError, match=r"after epoch 1 .*non-finite latents: 1 of 600"):
        gsp.train(cfg, zt, yt, zt[:100], yt[:100], progress=False)


def test_focal_gamma_below_one_trains_on_confident_data():
    # a separable toy drives p_t to 1 within a few epochs: gamma 0.5 made the params NaN before
    rng = np.random.default_rng(0)
    z = rng.normal(size=(2000, 8)).astype(np.float32)
    y = (z[:, 0] > 0).astype(np.float32)
    z[:, 0] *= 20
    cfg = gsp.GSPConfig(hidden=(32,), epochs=30, patience=30, batch_size=128, focal_gamma=0.5, learning_rate=0.05)
    params, hist = gsp.train(cfg, z[:1500], y[:1500], z[1500:], y[1500:], progress=False)
    p = np.asarray(gsp.make_predict(gsp.make_model(cfg))(params, z[1500:]))
    assert np.all(np.isfinite(p)) and float(metrics.auc_roc(y[1500:], p)) > 0.99


def test_a_second_training_with_the_same_settings_reuses_the_compiled_code_and_gives_the_same_params():
    import jax

    zt, yt = _toy(600, 0)
    cfg = gsp.GSPConfig(hidden=(16,), epochs=3, patience=3, batch_size=64, seed=3)
    a, _ = gsp.train(cfg, zt, yt, zt[:200], yt[:200], progress=False)
    made = gsp._trainer(cfg, len(zt) // cfg.batch_size, yt)
    gsp.train(cfg, zt, yt, zt[200:], yt[200:], progress=False)  # other early-stopping data
    assert gsp._trainer(cfg, len(zt) // cfg.batch_size, yt) is made
    # the same as freshly made functions give, bit for bit
    gsp._made_trainer.cache_clear()
    c, _ = gsp.train(cfg, zt, yt, zt[:200], yt[:200], progress=False)
    assert gsp._trainer(cfg, len(zt) // cfg.batch_size, yt) is not made
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(c), strict=True):
        np.testing.assert_array_equal(x, y)
    # other labels (another class weight for weighted BCE) get their own functions
    other = gsp._trainer(cfg, len(zt) // cfg.batch_size, 1 - yt)
    assert other is not gsp._trainer(cfg, len(zt) // cfg.batch_size, yt)
