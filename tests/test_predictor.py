import os
import pickle
from pathlib import Path

import jax
import numpy as np
import pytest

import jpg
from jpg import bench, data
from jpg.xla_cpu import SMALL_BATCH, own_cpu_device


@pytest.fixture(scope="module")
def predictor(smoke_workdir):
    return jpg.load_gsp(smoke_workdir)


@pytest.fixture(scope="module")
def obs(smoke_workdir):
    return data.load(smoke_workdir / "data", "test")


def test_one_and_batch_agree(predictor, obs):
    p1 = predictor(obs["rgb"][0], obs["depth"][0], obs["mask"][0])
    assert isinstance(p1, float) and 0.0 <= p1 <= 1.0
    pb = predictor(obs["rgb"][:6], obs["depth"][:6], obs["mask"][:6])
    assert pb.shape == (6,)
    assert pb[0] == pytest.approx(p1, abs=1e-6)
    singles = [predictor(obs["rgb"][i], obs["depth"][i], obs["mask"][i]) for i in range(6)]
    np.testing.assert_allclose(pb, singles, atol=1e-6)
    # a batch above SMALL_BATCH runs the other compiled predictor: the same P
    n = len(obs["rgb"])
    assert n > SMALL_BATCH
    big = predictor(obs["rgb"][:n], obs["depth"][:n], obs["mask"][:n])
    np.testing.assert_allclose(big[:6], singles, atol=1e-5)
    z = predictor.encode(obs["rgb"][0], obs["depth"][0], obs["mask"][0])
    assert z.shape == (128,)
    assert predictor.encode(obs["rgb"][:3], obs["depth"][:3], obs["mask"][:3]).shape == (3, 128)
    np.testing.assert_allclose(predictor.predict_latent(z[None])[0], p1, atol=1e-6)


def test_matches_the_gsp_stage(predictor, obs, smoke_workdir):
    lat = np.load(smoke_workdir / "gsp" / "latents.npz")
    np.testing.assert_allclose(predictor.encode(obs["rgb"], obs["depth"], obs["mask"]), lat["z_test"], atol=1e-5)


def test_the_observation_changes_the_prediction(predictor, obs):
    p = predictor(obs["rgb"], obs["depth"], obs["mask"])
    assert np.ptp(p) > 0  # not a constant


def _one_pixel(d, value):
    d = d.copy()
    d[10, 20] = value
    return d


def test_one_bad_depth_pixel_in_a_batch_is_refused(predictor, obs):
    d = obs["depth"][:2].copy()
    d[1, 5, 7] = np.nan  # the second observation only
    with pytest.raises(ValueError, match="finite"):
        predictor(obs["rgb"][:2], d, obs["mask"][:2])
    d[1, 5, 7] = 2.0  # beyond the far plane
    with pytest.raises(ValueError, match="camera's range"):
        predictor(obs["rgb"][:2], d, obs["mask"][:2])


@pytest.mark.parametrize(
    "change, exc, words",
    [
        (lambda r, d, m: (r.astype(np.float32), d, m), TypeError, "rgb must have dtype uint8"),
        (lambda r, d, m: (r, d.astype(np.float64), m), TypeError, "depth must have dtype float32"),
        (lambda r, d, m: (r[:32], d, m), ValueError, r"rgb must have shape \(64, 64, 3\)"),
        (lambda r, d, m: (r, d[None, None], m), ValueError, "depth must have shape"),
        (lambda r, d, m: (r, np.where(d > 0, np.nan, d).astype(np.float32), m), ValueError, "finite"),
        (lambda r, d, m: (r, _one_pixel(d, np.nan), m), ValueError, "finite"),  # one pixel among good ones
        (lambda r, d, m: (r, _one_pixel(d, np.inf), m), ValueError, "finite"),
        (lambda r, d, m: (r, _one_pixel(d, -np.inf), m), ValueError, "finite"),
        (lambda r, d, m: (r, d + np.float32(5.0), m), ValueError, "camera's range"),
        (lambda r, d, m: (r, _one_pixel(d, -0.5), m), ValueError, r"camera's range .* got \[-0.5000"),
        (lambda r, d, m: (r, d, m * 3), ValueError, "only 0 and 1"),
        (lambda r, d, m: (r[None], d[None], m[None][:, :, :]), None, None),
        (lambda r, d, m: (r[None].repeat(2, 0), d[None], m[None]), ValueError, "share their batch shape"),
        (lambda r, d, m: (r.tolist(), d, m), TypeError, "numpy array"),
    ],
)
def test_bad_input_is_refused(predictor, obs, change, exc, words):
    predictor(obs["rgb"][0], obs["depth"][0], obs["mask"][0])  # compiled: one observation may take the fast path
    assert predictor._programs.compiled_small is not None
    args = change(obs["rgb"][0], obs["depth"][0], obs["mask"][0])
    if exc is None:
        assert predictor(*args).shape == (1,)
        return
    with pytest.raises(exc, match=words):
        predictor(*args)


@pytest.mark.parametrize("own_client", [True, False])
def test_one_good_observation_skips_the_general_checks_with_the_same_p(smoke_workdir, obs, monkeypatch, own_client):
    predictor = jpg.load_gsp(smoke_workdir, own_client=own_client)  # fresh: nothing compiled yet
    r, d, m = obs["rgb"], obs["depth"], obs["mask"]
    assert predictor._programs.compiled_small is None
    first = predictor(r[0], d[0], m[0])  # the general path, which compiles the small-batch programs
    assert predictor._programs.compiled_small is not None
    general = [float(predictor(r[i : i + 1], d[i : i + 1], m[i : i + 1])[0]) for i in range(4)]
    lo, hi = predictor.depth_range_m
    edge = d[1].copy()
    edge[0, 0], edge[0, 1] = lo - 1e-3 / 2, hi + 1e-3 / 2  # inside the tolerance on both sides
    unpickled = pickle.loads(pickle.dumps(d[2]))  # its dtype is another object, equal by value
    odd = [(r[3], np.asfortranarray(d[3]), m[3]), (r[1], edge, m[1]), (r[2], unpickled, m[2])]
    odd_general = [float(predictor(a[None], b[None], c[None])[0]) for a, b, c in odd]

    def fail(*args):
        raise AssertionError("one good observation ran the general checks")

    monkeypatch.setattr(type(predictor), "_check", fail)
    assert [predictor(r[i], d[i], m[i]) for i in range(4)] == general
    assert general[0] == first
    assert [predictor(*args) for args in odd] == odd_general  # non-contiguous, at the edges, unpickled
    # anything the fast path does not take goes to the general checks
    for args in (
        (r[0], d[0].astype(">f4"), m[0]),  # float32 in the other byte order
        (r[0], np.ma.masked_array(d[0]), m[0]),  # good values in an ndarray subclass
        (r[0], _one_pixel(d[0], np.nan), m[0]),
        (r[0], _one_pixel(d[0], 2.0), m[0]),
        (r[0], d[0], m[0] * 2),
        (r[0][None], d[0][None], m[0][None]),
    ):
        with pytest.raises(AssertionError, match="general checks"):
            predictor(*args)


def test_missing_checkpoints(tmp_path):
    with pytest.raises(FileNotFoundError, match="no ae checkpoint"):
        jpg.load_gsp(tmp_path)


def test_a_view_without_the_target_has_p_zero():
    """P of a view with no target pixel is 0 (defined, not the GSP's guess); any pixel restores it."""
    from tests.conftest import tiny_predictor

    pred = tiny_predictor(0)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    depth = rng.uniform(0.55, 0.6, (2, 64, 64)).astype(np.float32)
    mask = np.zeros((2, 64, 64), np.uint8)
    mask[1, 30:33, 30:33] = 1
    p = pred(rgb, depth, mask)
    assert p[0] == 0.0 and 0.0 < p[1] < 1.0
    z = pred.encode(rgb, depth, mask)
    np.testing.assert_array_equal(pred.predict_latent(z, mask), p)
    assert pred.predict_latent(z)[0] > 0.0  # without the masks: the network's own value


def test_encode_predict_is_the_latent_and_its_p(predictor, obs):
    z, p = predictor.encode_predict(obs["rgb"][0], obs["depth"][0], obs["mask"][0])
    np.testing.assert_array_equal(z, predictor.encode(obs["rgb"][0], obs["depth"][0], obs["mask"][0]))
    assert isinstance(p, float) and p == float(predictor.predict_latent(z[None], obs["mask"][:1])[0])
    empty = np.zeros_like(obs["mask"][0])
    assert predictor.encode_predict(obs["rgb"][0], obs["depth"][0], empty)[1] == 0.0  # no target pixels


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="own_cpu_device needs os.sched_setaffinity")
def test_small_batches_on_the_own_client_give_jax_clients_bits(predictor, obs, smoke_workdir):
    """One observation and a batch of 3 run on the private client (not JAX's) and give the
    same P and latents, bit for bit, as the same predictor on JAX's client."""
    shared = jpg.load_gsp(smoke_workdir, own_client=False)
    one = (obs["rgb"][0], obs["depth"][0], obs["mask"][0])
    three = (obs["rgb"][:3], obs["depth"][:3], obs["mask"][:3])
    assert predictor(*one) == shared(*one)
    np.testing.assert_array_equal(predictor(*three), shared(*three))
    np.testing.assert_array_equal(predictor.encode(*one), shared.encode(*one))
    z, p = predictor.encode_predict(*one)
    z2, p2 = shared.encode_predict(*one)
    np.testing.assert_array_equal(z, z2)
    assert p == p2
    own = predictor.small_batch_device
    assert own is not None and own is own_cpu_device() and shared.small_batch_device is None
    assert own.client is not jax.devices("cpu")[0].client
    with pytest.raises(ValueError, match="one observation"):
        predictor.encode_predict(*three)


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="thread_use reads Linux's /proc")
def test_one_observation_runs_on_the_calling_thread_alone(predictor, obs, smoke_workdir):
    """On the own client no other thread works or is woken for one observation; on JAX's
    client (async dispatch, a pool of one thread per CPU) others do."""
    one = (obs["rgb"][0], obs["depth"][0], obs["mask"][0])
    for pred in (predictor, jpg.load_gsp(smoke_workdir, own_client=False)):
        pred(*one)
        use = {g["group"]: g for g in bench.thread_use(lambda p=pred: p(*one), calls=200)}
        others = sum(g["cpu_us_per_call"] for k, g in use.items() if k != "calling thread")
        if pred is predictor:
            assert others < 5 and use["calling thread"]["wakeups_per_call"] < 0.1
            assert use["calling thread"]["cpu_us_per_call"] > 50  # the model's work is there
        else:
            assert others > 20


def test_without_an_own_client_small_batches_use_jaxs(monkeypatch, obs, smoke_workdir):
    """Where the private client cannot be made (here: affinity refused), a warning says so
    and one observation runs on JAX's client with the same P."""
    import jpg.xla_cpu as xla_cpu

    def refuse(*args):
        raise OSError("affinity refused")

    monkeypatch.setattr(xla_cpu.os, "sched_setaffinity", refuse)
    monkeypatch.setattr(xla_cpu, "_OWN", {"pid": None, "client": None})
    pred = jpg.load_gsp(smoke_workdir)
    one = (obs["rgb"][0], obs["depth"][0], obs["mask"][0])
    with pytest.warns(UserWarning, match="affinity refused"):
        p = pred(*one)
    assert pred.small_batch_device is None
    assert p == jpg.load_gsp(smoke_workdir, own_client=False)(*one)


def test_a_large_batch_in_chunks_gives_each_observations_p(predictor, obs):
    from jpg.xla_cpu import BATCH_CHUNK

    n = len(obs["rgb"])
    reps = -(-(2 * BATCH_CHUNK + 5) // n)  # more than two chunks, the last one partial
    rgb, depth, mask = (np.concatenate([obs[k]] * reps)[: 2 * BATCH_CHUNK + 5] for k in ("rgb", "depth", "mask"))
    p = predictor(rgb, depth, mask)
    z = predictor.encode(rgb, depth, mask)
    singles = np.array([predictor(obs["rgb"][i], obs["depth"][i], obs["mask"][i]) for i in range(n)])
    np.testing.assert_allclose(p, np.resize(singles, len(p)), atol=1e-5)
    assert z.shape == (len(p), 128)
    z_each = predictor.encode(obs["rgb"], obs["depth"], obs["mask"])
    np.testing.assert_allclose(z, np.resize(z_each, z.shape), atol=1e-5)
    # and against the whole batch in one program (the predictor before chunking), to float rounding
    whole = np.asarray(jax.jit(predictor._programs._fns[0])(rgb, depth, mask))
    np.testing.assert_allclose(p, whole, atol=1e-5)
