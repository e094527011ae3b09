"""``jpg.load_gsp(workdir)``: the trained encoder and GSP as one jitted predictor.

    predictor = jpg.load_gsp("runs/default")
    p = predictor(obs["rgb"], obs["depth"], obs["mask"])      # float, one observation
    p = predictor(rgb_batch, depth_batch, mask_batch)          # (B,) array
    z = predictor.encode(obs["rgb"], obs["depth"], obs["mask"])  # (128,) latent

P is 0 for a view without any target pixel (:func:`without_target_is_zero`). Inputs are
checked before they reach the network: rgb uint8 (H, W, 3), depth float32
(H, W) metres, finite, within the camera's range, mask uint8 (H, W) of 0/1, the same
leading batch shape for all three and the image size the autoencoder was trained on.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jpg import autoencoder as ae_lib
from jpg import calibration as calibration_lib
from jpg import ckpt, xla_cpu
from jpg import gsp as gsp_lib
from jpg.compiled import jit_method
from jpg.config import ConfigError, from_dict
from jpg.workdir import Workdir

SHIPPED_WEIGHTS = Path(__file__).resolve().parent / "weights"
# One observation as the env gives it (numpy arrays of exactly the right dtypes and shapes, depth
# within range, a 0/1 mask) is checked by type, dtype and shape tests and three bare ufunc reductions before
# the compiled program; anything else takes the general checks (:meth:`GraspPredictor._check`),
# which raise the errors. Right after the program (whose weights pass through the cache), every
# Python and numpy call costs several times what it costs in a loop, so this path counts.
_ND, _U8, _F32 = np.ndarray, np.dtype(np.uint8), np.dtype(np.float32)
_MIN, _MAX = np.minimum.reduce, np.maximum.reduce


def without_target_is_zero(p: jax.Array, mask: jax.Array) -> jax.Array:
    """P (B,) with 0 where the view (mask (B, H, W)) shows no pixel of the target.

    The GSP never saw such a view in training (every recorded attempt had its target in
    the workspace), so it says nothing there; a target out of sight cannot be grasped.
    """
    return jnp.where(jnp.any(mask > 0, axis=(-2, -1)), p, 0.0)


class GraspPredictor:
    """P(grasp success) from an observation; see the module docstring."""

    def __init__(
        self,
        ae_cfg,
        ae_params,
        gsp_cfg,
        gsp_params,
        image_shape,
        eye_height_m,
        depth_range_m,
        calibration=None,
        own_client: bool = True,
    ):
        self.ae_cfg, self.gsp_cfg = ae_cfg, gsp_cfg
        self.calibration = calibration or {"method": "none"}  # jpg.calibration.fit's map, applied to every P
        self._image_shape = tuple(image_shape)
        self.eye_height_m = float(eye_height_m)
        self._depth_range_m = tuple(depth_range_m)
        h, w = self.image_shape
        # what one observation must be, for _check and the fast path in __call__ alike
        self._shapes = ((h, w, 3), (h, w))  # rgb's; depth's and mask's
        self._depth_bounds = (self.depth_range_m[0] - 1e-3, self.depth_range_m[1] + 1e-3)  # 1 mm of slack
        self._ae_params, self._gsp_params = ae_params, gsp_params
        ae_model = ae_lib.make_model(ae_cfg, self.image_shape)
        gsp_model = self._gsp_model = gsp_lib.make_model(gsp_cfg)
        # patch order: alignment samples straight into the order in which the encoder needs
        # no transposes (the same latent; tests/test_predictor.py checks it against the stage's)
        inputs = ae_lib.make_inputs(ae_cfg, self.eye_height_m, patch_order=True)

        def encode(ae_p, rgb, depth, mask):
            return ae_model.apply({"params": ae_p}, inputs(rgb, depth, mask), method=ae_lib.AutoEncoder.encode)

        cal = self.calibration

        def prob(g_p, z):
            return calibration_lib.apply(cal, gsp_model.apply({"params": g_p}, z))

        def predict(rgb, depth, mask):
            return without_target_is_zero(prob(gsp_params, encode(ae_params, rgb, depth, mask)), mask)

        self._pure_encode = encode
        self._pure_prob = prob

        # The parameters are constants of the compiled predictor, not arguments: no pytree
        # to flatten and copy per call (a fifth of the latency of one observation).
        def latent(rgb, depth, mask):
            return encode(ae_params, rgb, depth, mask)

        def prob_of(z):
            return prob(gsp_params, z)

        # the compiled programs (by batch size, on which client: jpg.xla_cpu, the one seam to XLA)
        self._programs = xla_cpu.Programs(predict, latent, prob_of, own_client)
        self.own_client = self._programs.own_client

    @property
    def small_batch_device(self):
        """The private CPU client's device small batches run on, once they have compiled (None: JAX's)."""
        return self._programs.device

    def _small_batch(self):
        """``(predict, encode, prob)`` compiled for batches of up to SMALL_BATCH."""
        return self._programs.small()

    @property
    def image_shape(self) -> tuple[int, int]:
        """(H, W) of the images the autoencoder was trained on (fixed: the programs are compiled for it)."""
        return self._image_shape

    @property
    def depth_range_m(self) -> tuple[float, float]:
        """The camera's depth range in metres that inputs must lie in (fixed, as ``image_shape``)."""
        return self._depth_range_m

    @property
    def ae_params(self):
        """The encoder's parameters (fixed: the compiled predictor holds them as constants)."""
        return self._ae_params

    @property
    def gsp_params(self):
        """The GSP's parameters (fixed, as ``ae_params``)."""
        return self._gsp_params

    def pure_functions(self):
        """``(encode(ae_params, rgb, depth, mask) -> (B, latent), prob(gsp_params, z) -> (B,))``.

        The unchecked, unjitted functions behind the predictor, for use inside other jitted
        code (the SAC step loop); the parameters are ``self.ae_params`` and ``self.gsp_params``.
        """
        return self._pure_encode, self._pure_prob

    # ------------------------------------------------------------ checks
    def _check(self, rgb, depth, mask) -> tuple[tuple[int, ...], bool]:
        rgb_shape, hw = self._shapes
        for name, arr, dtype, tail in (
            ("rgb", rgb, np.uint8, rgb_shape),
            ("depth", depth, np.float32, hw),
            ("mask", mask, np.uint8, hw),
        ):
            if not isinstance(arr, (np.ndarray, jax.Array)):
                raise TypeError(f"{name} must be a numpy array, got {type(arr).__name__}")
            if arr.dtype != dtype:
                raise TypeError(f"{name} must have dtype {np.dtype(dtype).name}, got {arr.dtype}")
            if arr.shape[-len(tail) :] != tail or arr.ndim not in (len(tail), len(tail) + 1):
                raise ValueError(
                    f"{name} must have shape {tail} or (B, {', '.join(map(str, tail))}), got {tuple(arr.shape)}"
                )
        lead_rgb, lead_d, lead_m = rgb.shape[:-3], depth.shape[:-2], mask.shape[:-2]
        if not lead_rgb == lead_d == lead_m:
            raise ValueError(f"rgb, depth and mask must share their batch shape, got {lead_rgb}, {lead_d} and {lead_m}")
        d = np.asarray(depth)
        lo, hi = self.depth_range_m
        lo_ok, hi_ok = self._depth_bounds
        # the range test alone (a min and a max), which NaN (both propagate it) and infinity
        # fail too; a separate isfinite pass cost 5 % of one observation's latency
        d_min, d_max = d.min(), d.max()
        if not (lo_ok <= d_min and d_max <= hi_ok):
            if not np.all(np.isfinite(d)):
                raise ValueError("depth must be finite (metres from the camera); it holds NaN or infinity")
            raise ValueError(f"depth must lie in the camera's range [{lo}, {hi}] m, got [{d_min:.4f}, {d_max:.4f}]")
        m = np.asarray(mask)
        if m.max() > 1:
            raise ValueError(f"mask must hold only 0 and 1, got values up to {m.max()}")
        return lead_rgb, len(lead_rgb) == 0

    def __call__(self, rgb, depth, mask):
        """P(success): a float for one observation, a (B,) numpy array for a batch."""
        small = self._programs.compiled_small
        if small is not None and type(rgb) is _ND and type(depth) is _ND and type(mask) is _ND:
            rgb_shape, hw = self._shapes
            lo, hi = self._depth_bounds
            if (  # the general checks' conditions for one observation; NaN fails lo <= min
                rgb.dtype == _U8  # dtype objects compare by value (an unpickled array's is another object)
                and depth.dtype == _F32
                and mask.dtype == _U8
                and rgb.shape == rgb_shape
                and depth.shape == hw
                and mask.shape == hw
                and lo <= _MIN(depth, None)
                and _MAX(depth, None) <= hi
                and _MAX(mask, None) <= 1
            ):
                return float(np.asarray(small[0](rgb[None], depth[None], mask[None]))[0])
        _, single = self._check(rgb, depth, mask)
        if single:
            rgb, depth, mask = rgb[None], depth[None], mask[None]
        fn = self._small_batch()[0] if rgb.shape[0] <= xla_cpu.SMALL_BATCH else self._programs.predict
        p = np.asarray(fn(rgb, depth, mask))
        return float(p[0]) if single else p

    def encode(self, rgb, depth, mask):
        """The latent: (latent_dim,) for one observation, (B, latent_dim) for a batch."""
        _, single = self._check(rgb, depth, mask)
        if single:
            rgb, depth, mask = rgb[None], depth[None], mask[None]
        fn = self._small_batch()[1] if rgb.shape[0] <= xla_cpu.SMALL_BATCH else self._programs.encode
        z = np.asarray(fn(rgb, depth, mask))
        return z[0] if single else z

    def encode_predict(self, rgb, depth, mask) -> tuple[np.ndarray, float]:
        """``(z, p)`` of one observation in one call: its latent (:meth:`encode`) and P from
        that latent, 0 without target pixels (as :meth:`predict_latent`), for code that needs
        both (a policy sees the latent and P)."""
        _, single = self._check(rgb, depth, mask)
        if not single:
            raise ValueError(f"encode_predict takes one observation, got a batch of shape {tuple(rgb.shape[:-3])}")
        _, encode, prob = self._small_batch()
        z = encode(rgb[None], depth[None], mask[None])  # stays on its device for prob
        p = float(np.asarray(prob(z))[0]) if np.any(mask) else 0.0  # without_target_is_zero
        return np.asarray(z)[0], p

    def predict_latent(self, z, mask=None):
        """P(success) from latents (B, latent_dim) (for code that encodes once); with the
        observations' masks (B, H, W), 0 for a view without target pixels."""
        p = self._programs.prob(jnp.asarray(z, jnp.float32))
        return np.asarray(p if mask is None else without_target_is_zero(p, jnp.asarray(mask)))


MAX_IMAGE_SIDE = 1024


def _check_ae_meta(meta: dict, folder) -> None:
    """Every field of an autoencoder checkpoint's metadata that loading uses, before it is used
    (``image_shape`` sizes the template, and so the memory a load asks for)."""
    shape, eye, far = meta.get("image_shape"), meta.get("eye_height_m"), meta.get("depth_range_m")
    ckpt.require(type(meta.get("ae")) is dict, folder, "ae", "the autoencoder's settings (an object)", meta.get("ae"))
    ckpt.require(
        type(shape) is list and len(shape) == 2 and all(type(n) is int and 8 <= n <= MAX_IMAGE_SIDE for n in shape),
        folder,
        "image_shape",
        f"[height, width], ints in [8, {MAX_IMAGE_SIDE}]",
        shape,
    )
    ckpt.require(ckpt.is_number(eye, 0.01, 10.0), folder, "eye_height_m", "a number in [0.01, 10] m", eye)
    ckpt.require(
        ckpt.is_numbers(far, 2, 0.0, 10.0) and far[0] < far[1],
        folder,
        "depth_range_m",
        "[near, far] m, near < far",
        far,
    )
    ckpt.require(
        type(meta.get("encoder_only", False)) is bool, folder, "encoder_only", "true or false", meta.get("encoder_only")
    )


def _check_calibration(cal, folder) -> None:
    ok = cal is None or (type(cal) is dict and cal.get("method") in ("none", "temperature", "isotonic"))
    if ok and cal is not None and cal["method"] == "temperature":
        ok = ckpt.is_number(cal.get("temperature"), 1e-3, 1e3)
    if ok and cal is not None and cal["method"] == "isotonic":
        x, y = cal.get("x"), cal.get("y")
        ok = ckpt.is_numbers(x, None, 0.0, 1.0) and ckpt.is_numbers(y, len(x), 0.0, 1.0) and len(x) >= 1
    ckpt.require(ok, folder, "calibration", "null or a jpg.calibration.fit result", cal)


def load_autoencoder(ae_dir: str | Path):
    """The trained autoencoder of ``ae_dir``: (AEConfig, params, metadata)."""
    meta = ckpt.metadata(ae_dir)["user"]
    _check_ae_meta(meta, ae_dir)
    try:
        cfg = from_dict(ae_lib.AEConfig, meta["ae"], source=str(ae_dir))
    except ConfigError as e:
        raise ckpt.CheckpointError(f"checkpoint {ae_dir}: metadata field 'ae': {e}") from None
    shape = tuple(meta["image_shape"])
    x = jnp.zeros((1, *shape, ae_lib.IN_CHANNELS))
    template = ckpt.shape_template(ae_lib.make_model(cfg, shape).init, jax.random.key(0), x)
    template = template["params"]
    if meta.get("encoder_only"):  # an inference export (jpg.weights): the decoder and head stay behind
        template = {"encoder": template["encoder"]}
    params = ckpt.restore(ae_dir, template={"params": template})["params"]
    return cfg, params, meta


def load_gsp(path: str | Path | None = None, own_client: bool = True) -> GraspPredictor:
    """The predictor of a ``jpg.train`` workdir (``path/ckpt/ae`` and ``path/ckpt/gsp``).

    ``path`` may also be a folder holding ``ae/`` and ``gsp/`` checkpoint folders (what
    ``python -m jpg.weights export`` writes); without it, the weights shipped in the
    package (``jpg/weights/``, their card in ``jpg/weights/CARD.md``). ``own_client``:
    batches of up to ``SMALL_BATCH`` run on :func:`own_cpu_device` (false: on JAX's client).
    """
    root = Path(path) if path is not None else SHIPPED_WEIGHTS
    wd = Workdir(root)
    ae_dir, gsp_dir = (wd.ae, wd.gsp) if wd.ckpt.is_dir() else (root / "ae", root / "gsp")
    for d, stage in ((ae_dir, "ae"), (gsp_dir, "gsp")):
        if ckpt.latest_step(d) is None:
            raise FileNotFoundError(f"no {stage} checkpoint under {d}: run `python -m jpg.train` (stage {stage}) first")
    ae_cfg, ae_params, ae_meta = load_autoencoder(ae_dir)
    gsp_meta = ckpt.metadata(gsp_dir)["user"]
    _check_calibration(gsp_meta.get("calibration"), gsp_dir)
    ckpt.require(
        type(gsp_meta.get("gsp")) is dict, gsp_dir, "gsp", "the GSP's settings (an object)", gsp_meta.get("gsp")
    )
    try:
        gsp_cfg = from_dict(gsp_lib.GSPConfig, gsp_meta["gsp"], source=str(gsp_dir))
    except ConfigError as e:
        raise ckpt.CheckpointError(f"checkpoint {gsp_dir}: metadata field 'gsp': {e}") from None
    image_shape = tuple(ae_meta["image_shape"])
    gsp_model = gsp_lib.make_model(gsp_cfg)
    gsp_template = ckpt.shape_template(gsp_model.init, jax.random.key(0), jnp.zeros((1, ae_cfg.latent_dim)))["params"]
    gsp_params = ckpt.restore(gsp_dir, template={"params": gsp_template})["params"]
    return GraspPredictor(
        ae_cfg,
        ae_params,
        gsp_cfg,
        gsp_params,
        image_shape,
        ae_meta["eye_height_m"],
        ae_meta["depth_range_m"],
        gsp_meta.get("calibration"),
        own_client=own_client,
    )


def random_predictor(
    seed: int = 0,
    image_shape=(64, 64),
    eye_height_m: float = 0.6,
    far_m: float = 0.65,
    own_client: bool = True,
    ae_cfg: ae_lib.AEConfig | None = None,
    gsp_cfg: gsp_lib.GSPConfig | None = None,
):
    """A predictor with untrained weights (by default the default configs): for benchmarks
    and tests of code around the predictor, where the cost matters and the predictions do
    not. Smaller ``ae_cfg`` / ``gsp_cfg`` make one that compiles in a fraction of the time."""
    ae_cfg, gsp_cfg = ae_cfg or ae_lib.AEConfig(), gsp_cfg or gsp_lib.GSPConfig()
    k_ae, k_gsp = jax.random.split(jax.random.key(seed))
    x = jnp.zeros((1, *image_shape, ae_lib.IN_CHANNELS))
    ae_params = jit_method(ae_lib.make_model(ae_cfg, tuple(image_shape)), "init")(k_ae, x)["params"]
    # jitted, as the autoencoder's: run eagerly, every initialiser compiles on its own
    g_params = jit_method(gsp_lib.make_model(gsp_cfg), "init")(k_gsp, jnp.zeros((1, ae_cfg.latent_dim)))["params"]
    return GraspPredictor(
        ae_cfg, ae_params, gsp_cfg, g_params, image_shape, eye_height_m, (0.0, far_m), own_client=own_client
    )


# ------------------------------------------------------------------ scoring on a data set
