import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jpg import autoencoder as ae
from jpg import view


def test_space_to_depth_inverts_and_groups_patches():
    x = jnp.arange(2 * 4 * 6 * 3, dtype=jnp.float32).reshape(2, 4, 6, 3)
    y = ae.space_to_depth(x)
    assert y.shape == (2, 2, 3, 12)
    np.testing.assert_array_equal(ae.depth_to_space(y), x)
    # the first output pixel holds exactly the top-left 2x2 patch
    np.testing.assert_array_equal(np.sort(y[0, 0, 0]), np.sort(x[0, :2, :2].reshape(-1)))


def test_preprocess_channels():
    rgb = np.full((2, 8, 8, 3), 255, np.uint8)
    depth = np.full((2, 8, 8), 0.56, np.float32)
    mask = np.zeros((2, 8, 8), np.uint8)
    mask[:, 3, 3] = 1
    x = ae.preprocess(rgb, depth, mask, eye_height_m=0.6, height_scale_m=0.1)
    assert x.shape == (2, 8, 8, 5)
    np.testing.assert_allclose(x[..., :3], 1.0)
    np.testing.assert_allclose(x[..., 3], 0.4, rtol=1e-5)
    assert float(x[0, 3, 3, 4]) == 1.0 and float(x[..., 4].sum()) == 2.0


def _batch(n=16, seed=0):
    """Scenes of one coloured square each on a plain floor, the square being the target."""
    rng = np.random.default_rng(seed)
    rgb = np.full((n, 16, 16, 3), 120, np.uint8)
    depth = np.full((n, 16, 16), 0.6, np.float32)
    mask = np.zeros((n, 16, 16), np.uint8)
    for i in range(n):
        r, c = rng.integers(0, 12, 2)
        rgb[i, r : r + 4, c : c + 4] = rng.integers(0, 255, 3)
        depth[i, r : r + 4, c : c + 4] = 0.57
        mask[i, r : r + 4, c : c + 4] = 1
    return rgb, depth, mask, rng.integers(0, 2, n).astype(np.float32)


def test_shapes_and_a_train_step_lowers_the_loss():
    cfg = ae.AEConfig(
        latent_dim=8,
        channels=(8, 16),
        batch_size=16,
        augment=False,
        learning_rate=3e-3,
        align_to_target=False,
        aux_gsp_weight=0.0,
    )
    model = ae.make_model(cfg, (16, 16))
    tx = ae.make_optimizer(cfg, 200)
    state = ae.init_state(cfg, model, tx)
    rgb, depth, mask, y = _batch()
    enc = ae.make_encode(cfg, model, 0.6)
    assert enc(state.params, rgb, depth, mask).shape == (16, 8)
    step = ae.make_train_step(cfg, model, tx, 0.6)
    losses = []
    for _ in range(150):
        state, m = step(state, rgb, depth, mask, y)
        losses.append(float(m["loss"]))
    assert losses[-1] < 0.5 * losses[0]
    assert int(state.step) == 150


def test_aux_head_and_same_seed_same_result():
    cfg = ae.AEConfig(latent_dim=8, channels=(8, 16), aux_gsp_weight=1.0, centre_on_target=True)
    model = ae.make_model(cfg, (16, 16))
    tx = ae.make_optimizer(cfg, 10)
    rgb, depth, mask, y = _batch()
    runs = []
    step = ae.make_train_step(cfg, model, tx, 0.6)  # one compilation: the seeds are the question
    for _ in range(2):
        state = ae.init_state(cfg, model, tx)
        for _ in range(3):
            state, m = step(state, rgb, depth, mask, y)
        assert "aux_focal" in m
        runs.append(jax.tree_util.tree_leaves(state.params))
    assert all(np.array_equal(a, b) for a, b in zip(*runs))


def test_image_size_must_fit_the_layers():
    with pytest.raises(ValueError, match="divisible by 2\\^4"):
        ae.make_model(ae.AEConfig(), (60, 64))


def test_patch_order_makes_space_to_depth_a_reshape():
    rows, cols = view.patch_order(16, 8, 3)
    assert sorted(zip(rows.tolist(), cols.tolist())) == [
        (r, c) for r in range(16) for c in range(8)
    ]  # every pixel once
    x = np.random.default_rng(0).normal(size=(16, 8, 3)).astype(np.float32)
    flat = x[rows, cols]  # (128, 3) in patch order
    img = jnp.asarray(x)
    for level in range(1, 4):  # space_to_depth of the image == a reshape of its patch-ordered pixels
        img = ae.space_to_depth(img)
        flat = flat.reshape(flat.shape[0] // 4, 4 * flat.shape[1])
        r, c = view.patch_order(16 >> level, 8 >> level, 3 - level)  # still in patch order; row-major at the end
        np.testing.assert_array_equal(np.asarray(img)[r, c], flat)
    np.testing.assert_array_equal(np.asarray(img).reshape(flat.shape), flat)
    with pytest.raises(ValueError, match="divisible by 2\\^3"):
        view.patch_order(12, 8, 3)


@pytest.mark.parametrize("mode", ["align", "centre", "plain"])
def test_patch_ordered_input_gives_the_same_latent(mode):
    """Four levels, as the default encoder has (the patch order depends on their number),
    with narrow layers; jitted, as the predictor runs it."""
    cfg = ae.AEConfig(
        latent_dim=8, channels=(4, 4, 8, 8), align_to_target=mode == "align", centre_on_target=mode == "centre"
    )
    rng = np.random.default_rng(1)
    n = 20
    rgb = rng.integers(0, 256, (n, 64, 64, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 0.6, (n, 64, 64)).astype(np.float32)
    mask = np.zeros((n, 64, 64), np.uint8)
    for i in range(n - 1):  # a turned bar, anywhere (some near the border); the last view has no target
        r, c = rng.integers(3, 61, 2)
        for t in range(-6, 7):
            mask[i, np.clip(r + t // 2, 0, 63), np.clip(c + t, 0, 63)] = 1
    model = ae.make_model(cfg, (64, 64))
    params = jax.jit(model.init)(jax.random.key(0), jnp.zeros((1, 64, 64, ae.IN_CHANNELS)))["params"]
    image, patches = ae.make_inputs(cfg, 0.6), ae.make_inputs(cfg, 0.6, patch_order=True)
    assert jax.eval_shape(patches, rgb, depth, mask).shape == (n, 64 * 64, ae.IN_CHANNELS)

    def encode(inputs, *obs):
        run = jax.jit(lambda *o: model.apply({"params": params}, inputs(*o), method=ae.AutoEncoder.encode))
        return np.asarray(run(*obs))

    z = encode(image, rgb, depth, mask)
    assert np.ptp(z, axis=0).max() > 1e-3  # the views differ, so a wrong pixel order would show
    np.testing.assert_allclose(encode(patches, rgb, depth, mask), z, atol=1e-5)
    np.testing.assert_allclose(encode(patches, rgb[:1], depth[:1], mask[:1]), z[:1], atol=1e-5)


def test_patch_conv_is_dense_on_patches():
    """The predictor's first layer (a stride-4 convolution of the patch-order view) computes
    nn.Dense's product on the (B, N/4, 4C) patches, and refuses any other contraction."""
    rng = np.random.default_rng(3)
    patches = jnp.asarray(rng.standard_normal((2, 16, 20)), jnp.float32)
    kernel = jnp.asarray(rng.standard_normal((20, 7)), jnp.float32)
    dims = (((2,), (0,)), ((), ()))
    got = ae.patch_conv(patches, kernel, dims)
    np.testing.assert_allclose(got, jax.lax.dot_general(patches, kernel, dims), rtol=1e-5, atol=1e-5)
    assert got.shape == (2, 16, 7)
    with pytest.raises(ValueError, match="Dense's product"):
        ae.patch_conv(patches, kernel, (((1,), (0,)), ((), ())))


def test_d4_is_the_eight_symmetries():
    x = jnp.arange(16.0).reshape(1, 4, 4, 1)
    outs = {tuple(np.asarray(ae.d4(x, jnp.int32(k))).ravel()) for k in range(8)}
    assert len(outs) == 8
    np.testing.assert_array_equal(ae.d4(x, jnp.int32(0)), x)


def test_d2_keeps_the_axes():
    x = jnp.arange(16.0).reshape(1, 4, 4, 1)
    outs = [np.asarray(ae.d2(x, jnp.int32(k))) for k in range(4)]
    assert len({o.tobytes() for o in outs}) == 4
    np.testing.assert_array_equal(outs[3], np.asarray(x)[:, ::-1, ::-1])


# ------------------------------------------------------- feature-major training layout
def test_scale_major_order_makes_every_space_to_depth_a_reshape_of_channels_pixels_samples():
    rows, cols = view.scale_major_order(16, 8, 3)
    assert sorted(zip(rows.tolist(), cols.tolist())) == [(r, c) for r in range(16) for c in range(8)]
    img = jnp.asarray(np.random.default_rng(0).normal(size=(2, 16, 8, 3)).astype(np.float32))
    for level in range(3):  # at each scale: the image there, in scale-major order, (C, N, B)
        h, w, levels = 16 >> level, 8 >> level, 3 - level
        r, c = view.scale_major_order(h, w, levels)
        fm = np.asarray(img)[:, r, c].transpose(2, 1, 0)
        ch, n, b = fm.shape
        img = ae.space_to_depth(img)  # channels (child, c)
        r, c = view.scale_major_order(h // 2, w // 2, levels - 1)
        # a reshape gives the next scale in scale-major order, channels (c, child)
        want = np.asarray(img)[:, r, c].reshape(b, n // 4, 4, ch).transpose(3, 2, 1, 0).reshape(4 * ch, n // 4, b)
        np.testing.assert_array_equal(fm.reshape(4 * ch, n // 4, b), want)
    with pytest.raises(ValueError, match="divisible by 2\\^3"):
        view.scale_major_order(12, 8, 3)


def _fm_case(aux, mode="align", seed=3):
    cfg = ae.AEConfig(
        latent_dim=8,
        channels=(4, 8, 8, 16),
        aux_gsp_weight=1.0 if aux else 0.0,
        align_to_target=mode == "align",
        centre_on_target=mode == "centre",
    )
    model = ae.make_model(cfg, (64, 32))
    params = jax.jit(model.init)(jax.random.key(seed), jnp.zeros((1, 64, 32, ae.IN_CHANNELS)))["params"]
    rng = np.random.default_rng(seed)
    n = 6
    rgb = rng.integers(0, 256, (n, 64, 32, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 0.6, (n, 64, 32)).astype(np.float32)
    mask = np.zeros((n, 64, 32), np.uint8)
    mask[:, 20:27, 9:13] = 1
    return cfg, model, params, (rgb, depth, mask), rng.integers(0, 2, n).astype(np.float32)


@pytest.mark.parametrize("aux", [True, False])
def test_the_feature_major_network_is_the_modules_network(aux):
    cfg, model, params, obs, _ = _fm_case(aux)
    x_img = jax.jit(ae.make_inputs(cfg, 0.6))(*obs)
    x_fm = jax.jit(ae.make_fm_inputs(cfg, 0.6))(*obs)
    rows, cols = view.scale_major_order(64, 32, 4)
    to_fm = lambda a: np.asarray(a)[:, rows, cols].transpose(2, 1, 0)  # noqa: E731
    np.testing.assert_allclose(to_fm(x_img), x_fm, atol=2e-5)
    recon, z, logit = jax.jit(model.apply)({"params": params}, x_img)
    kernels_t = ae.fm_kernels_t(params, (64, 32))
    fm_apply = jax.jit(ae.fm_apply, static_argnums=2)
    for kt in (None, kernels_t):
        r2, z2, l2 = fm_apply(params, jnp.asarray(to_fm(x_img)), (64, 32), kt)
        np.testing.assert_allclose(z2.T, z, atol=1e-5)
        np.testing.assert_allclose(r2, to_fm(recon), atol=1e-5)
        np.testing.assert_allclose(l2, logit, atol=1e-5)
        assert aux or not np.any(np.asarray(l2))


@pytest.mark.parametrize("mode", ["align", "centre"])
def test_feature_major_augmentation_is_the_image_orders(mode):
    """Aligned views: d2's flips folded into the sampled pixels; others: d4 on the image."""
    cfg, _, _, obs, _ = _fm_case(True, mode)
    rows, cols = view.scale_major_order(64, 32, 4)
    group = ae.d2 if mode == "align" else ae.d4
    image = jax.jit(lambda *o, k: group(ae.make_inputs(cfg, 0.6)(*o), k))
    fm = jax.jit(ae.make_fm_inputs(cfg, 0.6))
    if mode == "centre":  # d4's quarter turns need a square view
        obs = tuple(np.ascontiguousarray(np.concatenate([a, a], axis=2)) for a in obs)
        rows, cols = view.scale_major_order(64, 64, 4)
    for k in range(4 if mode == "align" else 8):
        want = np.asarray(image(*obs, k=jnp.int32(k)))[:, rows, cols].transpose(2, 1, 0)
        np.testing.assert_allclose(fm(*obs, jnp.int32(k)), want, atol=2e-5)


def test_the_training_steps_gradient_is_the_image_orders():
    """The custom product's backward (kernels read transposed, given apart) against autodiff
    of the modules in image order, on the same loss."""
    cfg, model, params, obs, label = _fm_case(True)
    x_img = jax.jit(ae.make_inputs(cfg, 0.6))(*obs)
    x_fm = jax.jit(ae.make_fm_inputs(cfg, 0.6))(*obs)
    kernels_t = ae.fm_kernels_t(params, (64, 32))

    def loss_image(p):
        recon, _, logit = model.apply({"params": p}, x_img)
        return ae.reconstruction_loss(recon, x_img, cfg.mask_weight)[0] + ae.focal_loss(logit, label).mean()

    def loss_fm(p):
        recon, _, logit = ae.fm_apply(p, x_fm, (64, 32), kernels_t)
        return (
            ae.reconstruction_loss(recon, x_fm, cfg.mask_weight, channel_axis=0)[0] + ae.focal_loss(logit, label).mean()
        )

    (l1, g1), (l2, g2) = (jax.jit(jax.value_and_grad(f))(params) for f in (loss_image, loss_fm))
    np.testing.assert_allclose(l1, l2, rtol=1e-5)
    for a, b in zip(jax.tree_util.tree_leaves(g1), jax.tree_util.tree_leaves(g2)):
        np.testing.assert_allclose(b, a, rtol=2e-3, atol=1e-5 * float(np.abs(a).max()) + 1e-8)


def test_a_second_training_with_the_same_settings_reuses_the_compiled_code_and_gives_the_same_params(tmp_path):
    """ae.train's programs are made once per setting (a resumed stage, a rerun compile
    nothing again) and compute what freshly made ones do, bit for bit; another setting gets
    its own."""
    rgb, depth, mask, y = _batch(32)
    split = {"rgb": rgb, "depth": depth, "mask": mask, "label": y}
    cfg = ae.AEConfig(latent_dim=8, channels=(8, 16), batch_size=16, epochs=1, centre_on_target=True)
    a, _ = ae.train(cfg, split, split, 0.6, tmp_path / "a", progress=False)
    made = ae._trainer(cfg, (16, 16), 2, 0.6)
    before = made[2].update._cache_size()
    b, _ = ae.train(cfg, split, split, 0.6, tmp_path / "b", progress=False)
    assert ae._trainer(cfg, (16, 16), 2, 0.6) is made and made[2].update._cache_size() == before
    ae._trainer.cache_clear()
    c, _ = ae.train(cfg, split, split, 0.6, tmp_path / "c", progress=False)
    assert ae._trainer(cfg, (16, 16), 2, 0.6) is not made
    for x, u, v in zip(*(jax.tree_util.tree_leaves(p) for p in (a, b, c)), strict=True):
        assert np.array_equal(x, u) and np.array_equal(x, v)
    assert ae._trainer(cfg, (16, 16), 3, 0.6) is not ae._trainer(cfg, (16, 16), 2, 0.6)  # other schedule
