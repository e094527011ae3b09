import hashlib
import json
import os
import pickle
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import linen as nn

from jpg import ckpt
from jpg.ckpt import CheckpointError


def make_tree(in_dim=4, seed=0):
    model = nn.Sequential([nn.Dense(8), nn.relu, nn.Dense(2)])
    params = model.init(jax.random.key(seed), jnp.ones((1, in_dim)))["params"]
    opt = optax.adamw(1e-3).init(params)
    return {"params": params, "opt_state": opt, "step": jnp.int32(7), "rng": jax.random.key_data(jax.random.key(3))}


def trees_equal(a, b):
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    return ta == tb and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


def test_round_trip_and_layout(tmp_path):
    tree = make_tree()
    folder = ckpt.save(tmp_path, 5, tree, {"note": "hello"})
    assert folder == tmp_path / "5"
    assert (folder / "state.pkl").is_file() and (folder / "metadata.json").is_file()
    assert ckpt.latest_step(tmp_path) == 5
    back = ckpt.restore(tmp_path, template=tree)
    assert trees_equal(back, tree)
    assert type(back["opt_state"]) is type(tree["opt_state"])
    assert ckpt.metadata(tmp_path)["user"] == {"note": "hello"}
    plain = ckpt.restore(tmp_path)  # no template: plain dict of numpy arrays
    np.testing.assert_array_equal(plain["params"]["layers_0"]["kernel"], tree["params"]["layers_0"]["kernel"])


def test_keep_last_n_and_latest(tmp_path):
    for s in range(5):
        ckpt.save(tmp_path, s, make_tree(seed=s), keep=2)
    assert ckpt.steps(tmp_path) == [3, 4]
    assert trees_equal(ckpt.restore(tmp_path, step=3, template=make_tree()), make_tree(seed=3))
    with pytest.raises(CheckpointError, match="no complete checkpoint at step 1"):
        ckpt.restore(tmp_path, step=1)
    assert ckpt.latest_step(tmp_path / "nothing") is None
    with pytest.raises(CheckpointError, match="no checkpoint in"):
        ckpt.restore(tmp_path / "nothing")


def test_exception_mid_write_keeps_previous(tmp_path, monkeypatch):
    old = make_tree(seed=1)
    ckpt.save(tmp_path, 1, old)
    real_write = ckpt._write
    calls = []

    def failing_write(path, data):
        calls.append(path)
        real_write(path, data[: len(data) // 2])  # half the file, then the crash
        raise OSError("disk full")

    monkeypatch.setattr(ckpt, "_write", failing_write)
    with pytest.raises(OSError, match="disk full"):
        ckpt.save(tmp_path, 2, make_tree(seed=2))
    monkeypatch.setattr(ckpt, "_write", real_write)
    assert calls, "the failing write was never reached"
    assert ckpt.latest_step(tmp_path) == 1
    assert trees_equal(ckpt.restore(tmp_path, template=old), old)
    assert list(tmp_path.glob(".tmp-*")), "the crashed save should leave its temporary folder"
    ckpt.save(tmp_path, 3, make_tree(seed=3))  # the next save cleans the leftovers
    assert not list(tmp_path.glob(".tmp-*"))
    assert ckpt.steps(tmp_path) == [1, 3]


def test_killed_process_mid_save_keeps_previous(tmp_path):
    old = make_tree(seed=1)
    ckpt.save(tmp_path, 1, old)
    script = textwrap.dedent(
        f"""
        import os, jax, jax.numpy as jnp
        from jpg import ckpt
        real = ckpt._write
        def dying(path, data):
            real(path, data[:100])
            os._exit(9)  # killed: no cleanup, no exception handling
        ckpt._write = dying
        ckpt.save({str(tmp_path)!r}, 2, {{"w": jnp.ones((256, 256))}})
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=120)
    assert proc.returncode == 9, proc.stderr.decode()
    assert ckpt.latest_step(tmp_path) == 1
    assert trees_equal(ckpt.restore(tmp_path, template=old), old)


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _plant(folder, payload: bytes):
    """Replace a checkpoint's state with ``payload`` and fix up its hash, as an attacker would."""
    (folder / "state.pkl").write_bytes(payload)
    meta = json.loads((folder / "metadata.json").read_text())
    meta["sha256"] = hashlib.sha256(payload).hexdigest()
    meta["bytes"] = len(payload)
    (folder / "metadata.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("kind", ["os.system", "builtins.eval", "subprocess.Popen"])
def test_hostile_pickle_is_refused_and_never_runs(tmp_path, kind):
    folder = ckpt.save(tmp_path / "ck", 1, make_tree())
    marker = tmp_path / "pwned"
    if kind == "os.system":
        payload = pickle.dumps({"params": _Evil(marker)})
    elif kind == "builtins.eval":
        payload = b"cbuiltins\neval\n(V__import__('os').system('touch " + str(marker).encode() + b"')\ntR."
    else:
        payload = b"csubprocess\nPopen\n((Vtouch\nV" + str(marker).encode() + b"\nltR."
    _plant(folder, payload)
    with pytest.raises(CheckpointError, match="refusing to load"):
        ckpt.restore(tmp_path / "ck")
    assert not marker.exists()


def test_flipped_byte_is_refused(tmp_path):
    folder = ckpt.save(tmp_path, 1, make_tree())
    data = bytearray((folder / "state.pkl").read_bytes())
    data[len(data) // 2] ^= 0x01
    (folder / "state.pkl").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="sha256"):
        ckpt.restore(tmp_path, template=make_tree())


def test_template_of_another_shape_or_structure_names_the_leaf(tmp_path):
    ckpt.save(tmp_path, 1, make_tree(in_dim=4))
    with pytest.raises(CheckpointError, match=r"leaf /\S*layers_0/kernel has shape \(4, 8\).*\(5, 8\)"):
        ckpt.restore(tmp_path, template=make_tree(in_dim=5))
    other = make_tree()
    other["extra"] = jnp.zeros(3)
    with pytest.raises(CheckpointError, match="missing.*'/extra'"):
        ckpt.restore(tmp_path, template=other)
    wrong_dtype = make_tree()
    wrong_dtype["rng"] = wrong_dtype["rng"].astype(jnp.int32)
    with pytest.raises(CheckpointError, match="/rng has dtype uint32.*int32"):
        ckpt.restore(tmp_path, template=wrong_dtype)


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="non-negative integer"):
        ckpt.save(tmp_path, -1, make_tree())
    with pytest.raises(TypeError, match="not numeric data"):
        ckpt.save(tmp_path, 1, {"f": object()})
    assert ckpt.latest_step(tmp_path) is None
