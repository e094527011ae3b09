import hashlib
import io
import json
import os
import pickle
import pickletools
import re
import struct
import subprocess
import sys
import textwrap
import time
import tracemalloc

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
    real_write = ckpt.files.write_synced
    calls = []

    def failing_write(path, data):
        calls.append(path)
        real_write(path, data[: len(data) // 2])  # half the file, then the crash
        raise OSError("disk full")

    monkeypatch.setattr(ckpt.files, "write_synced", failing_write)
    with pytest.raises(OSError, match="disk full"):
        ckpt.save(tmp_path, 2, make_tree(seed=2))
    monkeypatch.setattr(ckpt.files, "write_synced", real_write)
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
        real = ckpt.files.write_synced
        def dying(path, data):
            real(path, data[:100])
            os._exit(9)  # killed: no cleanup, no exception handling
        ckpt.files.write_synced = dying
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


# ------------------------------------------------------------ hostile payloads, by hand
def _u(s: str) -> bytes:
    """BINUNICODE: a str by its 4-byte length."""
    b = s.encode()
    return b"X" + struct.pack("<I", len(b)) + b


def _forged_array(module: bytes, dtype: str, flags: int, elsize: int = -1) -> bytes:
    """What ``np.ndarray.__reduce__`` writes, with the dtype's state (BUILD -> dtype.__setstate__)
    chosen by the file: an object dtype without its list-pickle flag, or a void dtype whose
    flags claim objects, then filled from raw bytes, which become object pointers."""
    return (
        b"\x80\x02c" + module + b"\n_reconstruct\ncnumpy\nndarray\nK\x00\x85C\x01b\x87R"
        b"(K\x01K\x01\x85cnumpy\ndtype\n" + _u(dtype) + b"\x89\x88\x87R"
        b"(K\x03" + _u("|") + b"NNN" + struct.pack("<BiBiBI", 74, elsize, 74, -1, 74, flags) + b"tb"
        b"\x89C\x08AAAAAAAAtb."
    )


def _arr(name, shape, raw):
    """A payload in the new encoding: {"w": <array tuple>} (plain data, so pickle.dumps is exact)."""
    return pickle.dumps({"w": (ckpt._ARRAY, name, shape, raw)}, protocol=4)


def _dag(levels: int) -> bytes:
    """Lists x_i = [x_{i-1}, x_{i-1}] through the memo: 2**levels paths to walk."""
    out = b"\x80\x04]\x94"
    for i in range(1, levels):
        out += b"]\x94(h" + bytes([i - 1]) + b"h" + bytes([i - 1]) + b"e"
    return out + b"."


_EXT_SETUP = "import copyreg; copyreg.add_extension('os', 'system', 240)"  # as a library might

# name -> (payload given the marker path, regex the CheckpointError must match, setup code for the child)
HOSTILE = {
    "GLOBAL os.system": (lambda m: b"cos\nsystem\n(" + _u(f"touch {m}") + b"tR.", "refusing to load os.system", ""),
    "GLOBAL posix.system": (lambda m: b"cposix\nsystem\n(" + _u(f"touch {m}") + b"tR.", "refusing to load posix", ""),
    "STACK_GLOBAL posix.system": (
        lambda m: b"\x80\x04" + _u("posix") + _u("system") + b"\x93" + _u(f"touch {m}") + b"\x85R.",
        "refusing to load STACK_GLOBAL",
        "",
    ),
    "GLOBAL builtins.eval": (
        lambda m: b"cbuiltins\neval\n(" + _u(f"__import__('os').system('touch {m}')") + b"tR.",
        "refusing to load builtins.eval",
        "",
    ),
    "STACK_GLOBAL builtins.open": (
        lambda m: b"\x80\x04" + _u("builtins") + _u("open") + b"\x93" + _u(str(m)) + _u("w") + b"\x86R.",
        "refusing to load STACK_GLOBAL",
        "",
    ),
    "GLOBAL subprocess.Popen": (
        lambda m: b"csubprocess\nPopen\n((" + _u("touch") + _u(str(m)) + b"ltR.",
        "refusing to load subprocess.Popen",
        "",
    ),
    "INST os.system": (lambda m: b"(" + _u(f"touch {m}") + b"ios\nsystem\n.", "refusing to load INST", ""),
    "OBJ os.system": (lambda m: b"(cos\nsystem\n" + _u(f"touch {m}") + b"o.", "refusing to load os.system", ""),
    "REDUCE inside good data": (
        lambda m: b"\x80\x04}(" + _u("ok") + b"K\x01" + _u("evil") + b"cos\nsystem\n(" + _u(f"touch {m}") + b"tRu.",
        "refusing to load os.system",
        "",
    ),
    "numpy arange, protocol 4": (lambda m: pickle.dumps(np.arange(3), protocol=4), "refusing to load", ""),
    "numpy arange in a dict, protocol 2": (
        lambda m: pickle.dumps({"w": np.arange(3)}, protocol=2),
        "refusing to load BINPUT",  # the first opcode that is not data; GLOBAL numpy... follows
        "",
    ),
    "numpy scalar": (lambda m: pickle.dumps(np.float32(1.0), protocol=4), "refusing to load", ""),
    "numpy dtype": (lambda m: pickle.dumps(np.dtype("f4"), protocol=4), "refusing to load", ""),
    "numpy.core scalar by hand": (
        lambda m: b"cnumpy.core.multiarray\nscalar\ncnumpy\ndtype\n" + _u("f8") + b"\x85RC\x08AAAAAAAA\x86R.",
        "refusing to load numpy.core.multiarray.scalar",
        "",
    ),
    "forged object pointer (numpy.core)": (
        lambda m: _forged_array(b"numpy.core.multiarray", "O8", flags=0),
        "refusing to load numpy.core.multiarray._reconstruct",
        "",
    ),
    "forged object pointer (numpy._core)": (
        lambda m: _forged_array(b"numpy._core.multiarray", "O8", flags=0),
        "refusing to load numpy._core.multiarray._reconstruct",
        "",
    ),
    "void dtype claiming objects": (
        lambda m: _forged_array(b"numpy._core.multiarray", "V8", flags=61, elsize=8),
        "refusing to load numpy._core.multiarray._reconstruct",
        "",
    ),
    **{
        f"dtype {name!r}": (lambda m, name=name: _arr(name, [1], b"AAAAAAAA"), "has dtype", "")
        for name in [
            "object",
            "O",
            "O8",
            "V8",
            "|V8",
            "[('a', '<i4'), ('b', 'O')]",
            [["a", "<i4"]],
            "<U4",
            "|S4",
            "datetime64",
            "datetime64[ns]",
            "m8",
            "float128",
            "bfloat16",
            "<f4",
            "FLOAT32",
        ]
    },
    "PERSID": (lambda m: b"Pos.system\n.", "refusing to load PERSID", ""),
    "BINPERSID": (lambda m: b"\x80\x04" + _u(f"touch {m}") + b"Q.", "refusing to load BINPERSID", ""),
    "EXT1, registered to os.system": (
        lambda m: b"\x80\x02\x82\xf0(" + _u(f"touch {m}") + b"tR.",
        "refusing to load EXT1",
        _EXT_SETUP,
    ),
    "EXT2, registered to os.system": (
        lambda m: b"\x80\x02\x83\xf0\x00(" + _u(f"touch {m}") + b"tR.",
        "refusing to load EXT2",
        _EXT_SETUP,
    ),
    "EXT4, unregistered": (lambda m: b"\x80\x02\x84\x01\x02\x03\x04.", "refusing to load EXT4", ""),
    # deep, but within the opcode bound (ckpt._MAX_OPCODES), so that the depth checks are what refuse them
    "40,000 nested lists": (lambda m: b"\x80\x04" + b"]" * 40_000 + b"a" * 39_999 + b".", "nests", ""),
    "25,000 nested dicts": (lambda m: b"\x80\x04}" + (_u("k") + b"}") * 25_000 + b"s" * 25_000 + b".", "nests", ""),
    "90,000 nested tuples": (lambda m: b"\x80\x04K\x00" + b"\x85" * 90_000 + b".", "not an encoded array", ""),
    "a million empty lists": (lambda m: pickle.dumps([[] for _ in range(1_000_000)], protocol=4), "opcodes", ""),
    "a list inside itself": (lambda m: b"\x80\x04]\x94h\x00a.", "already seen", ""),
    "2**60 paths through shared lists": (lambda m: _dag(60), "already seen", ""),
    "BINBYTES8 of 2**40": (lambda m: b"\x80\x04\x8e" + struct.pack("<Q", 2**40) + b"abc.", "well-formed", ""),
    "BINUNICODE8 of 2**40": (lambda m: b"\x80\x04\x8d" + struct.pack("<Q", 2**40) + b"abc.", "well-formed", ""),
    "BINBYTES of 2**32-1": (lambda m: b"\x80\x04B" + struct.pack("<I", 2**32 - 1) + b"abc.", "well-formed", ""),
    "BINUNICODE of 2**32-1": (lambda m: b"\x80\x04X" + struct.pack("<I", 2**32 - 1) + b"abc.", "well-formed", ""),
    "LONG4 of 2**31-1": (lambda m: b"\x80\x04\x8b" + struct.pack("<i", 2**31 - 1) + b"abc.", "well-formed", ""),
    "FRAME of 2**40": (lambda m: b"\x80\x04\x95" + struct.pack("<Q", 2**40) + b"N.", "frame of", ""),
    "array bytes short": (lambda m: _arr("float32", [2, 3], b"\0" * 23), r"leaf /w holds 23 bytes.*needs 24", ""),
    "array bytes long": (lambda m: _arr("float32", [2, 3], b"\0" * 25), r"leaf /w holds 25 bytes.*needs 24", ""),
    "0-d array bytes long": (lambda m: _arr("float32", [], b"\0" * 8), r"leaf /w holds 8 bytes.*needs 4", ""),
    "empty array with bytes": (lambda m: _arr("int64", [0, 4], b"\0" * 8), r"leaf /w holds 8 bytes.*needs 0", ""),
    "negative shape": (lambda m: _arr("uint8", [-1], b""), "leaf /w has shape", ""),
    "bool in shape": (lambda m: _arr("uint8", [True], b"\0"), "leaf /w has shape", ""),
    "huge shape with a zero": (lambda m: _arr("uint8", [0, 2**70], b""), "leaf /w has shape", ""),
    "shape not a list": (lambda m: _arr("uint8", "12", b"\0"), "leaf /w has shape", ""),
    "data not bytes": (lambda m: _arr("uint8", [1], "A"), "not bytes", ""),
    "bool array byte 2": (lambda m: _arr("bool", [2], b"\x01\x02"), "bytes other than 0 and 1", ""),
    "tuple with another tag": (
        lambda m: pickle.dumps({"w": ("numpy", "uint8", [1], b"\0")}, protocol=4),
        "not an encoded array",
        "",
    ),
    "int key": (lambda m: pickle.dumps({1: 2}, protocol=4), "a key is int", ""),
    "bytes leaf": (lambda m: pickle.dumps({"w": b"abc"}, protocol=4), "leaf /w is bytes", ""),
    "set leaf": (lambda m: pickle.dumps({"w": {1, 2}}, protocol=4), "refusing to load EMPTY_SET", ""),
    "bytes after STOP": (lambda m: pickle.dumps({"w": 1}, protocol=4) + b"junk", "after its end", ""),
    "not a pickle": (lambda m: b"\xff\xfe garbage", "well-formed", ""),
}

_CHILD = textwrap.dedent(
    """
    import sys, time
    exec(sys.argv[2])
    from jpg import ckpt
    t = time.perf_counter()
    try:
        out = ckpt.restore(sys.argv[1])
    except ckpt.CheckpointError as e:
        print("REFUSED", round(time.perf_counter() - t, 3), e)
    except BaseException as e:
        print("OTHER", type(e).__name__, str(e)[:500])
        sys.exit(3)
    else:
        print("LOADED", repr(out)[:500])  # touches whatever it holds: a forged pointer segfaults here
        sys.exit(4)
    """
)


@pytest.mark.parametrize("case", list(HOSTILE))
def test_hostile_payload_is_refused_in_a_child_process(tmp_path, case):
    make, pattern, setup = HOSTILE[case]
    marker = tmp_path / "pwned"
    folder = ckpt.save(tmp_path / "ck", 1, {"w": np.zeros(2, np.float32)})
    _plant(folder, make(marker))  # sha256 matches, format is the new one: the loader itself must refuse
    assert ckpt.metadata(tmp_path / "ck")["format"] == ckpt.FORMAT
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, str(tmp_path / "ck"), setup], capture_output=True, text=True, timeout=120
    )
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"child exited {proc.returncode} (-11: a segfault): {out}"
    assert out.startswith("REFUSED"), out
    seconds, message = out.split(maxsplit=2)[1:]
    assert re.search(pattern, message), message
    assert float(seconds) < 10, f"refusing took {seconds}s"
    assert not marker.exists(), "the payload's code ran"


@pytest.mark.parametrize(
    "case",
    [
        "GLOBAL os.system",
        "STACK_GLOBAL posix.system",
        "INST os.system",
        "numpy arange, protocol 4",
        "forged object pointer (numpy._core)",
        "PERSID",
        "BINPERSID",
        "EXT1, registered to os.system",
    ],
)
def test_unpickler_alone_refuses_every_global_persistent_id_and_extension(tmp_path, case):
    """The second gate, without the opcode scan in front of it: find_class and persistent_load refuse."""
    import copyreg

    marker = tmp_path / "pwned"
    payload = HOSTILE[case][0](marker)
    copyreg.add_extension("os", "system", 240)  # registered: get_extension goes through find_class
    try:
        with pytest.raises(CheckpointError, match="refusing to load"):
            ckpt._DataOnlyUnpickler(io.BytesIO(payload)).load()
    finally:
        copyreg.remove_extension("os", "system", 240)
    assert not marker.exists()


@pytest.mark.parametrize("case", [c for c in HOSTILE if "2**" in c and "paths" not in c])
def test_huge_declared_length_allocates_nothing(case):
    payload = HOSTILE[case][0]("unused")
    tracemalloc.start()
    try:
        t = time.perf_counter()
        with pytest.raises(CheckpointError):
            ckpt._load(payload)
        seconds = time.perf_counter() - t
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert seconds < 1 and peak < 1 << 20, (seconds, peak)


def test_round_trip_is_bit_exact_and_keeps_dtypes(tmp_path):
    nan = np.array([0x7FC01234, 0xFFFFFFFF, 0x80000000], np.uint32).view(np.float32)  # NaN payloads, -0.0
    tree = {
        "params": make_tree()["params"],
        "meta": {"epoch": 3, "lr": 0.5, "done": True, "none": None, "name": "ae", "big": 2**70, "neg": -7},
        "zero_d": {"f32": np.float32(1.5), "f64": np.float64(-2.25), "i64": np.asarray(7, np.int64), "b": np.bool_(1)},
        "bool": np.array([[True, False], [False, True]]),
        "uint8": np.arange(256, dtype=np.uint8).reshape(16, 16),
        "int64": np.array([-(2**63), 2**63 - 1, 0], np.int64),
        "uint64": np.array([2**64 - 1], np.uint64),
        "f16": np.array([1e-4, 65504], np.float16),
        "c64": np.array([1 + 2j], np.complex64),
        "nan": nan,
        "big_endian": np.arange(4, dtype=">i4"),
        "fortran": np.asfortranarray(np.arange(6, dtype=np.float64).reshape(2, 3)),
        "empty": np.zeros((0, 3), np.float32),
        "tuple": (np.int8(-1), [np.uint16(9)]),
        np.str_("np_key"): 1,
    }
    ckpt.save(tmp_path, 1, tree)
    ops = {op.name for op, _, _ in pickletools.genops((tmp_path / "1" / "state.pkl").read_bytes())}
    assert ops <= ckpt._DATA_OPCODES and not ops & {"GLOBAL", "STACK_GLOBAL", "REDUCE", "BUILD"}
    back = ckpt.restore(tmp_path)
    want = ckpt.to_plain(tree)

    def check(w, g, path):
        if isinstance(w, dict):
            assert type(g) is dict and list(g) == list(w), path
            for k in w:
                check(w[k], g[k], f"{path}/{k}")
        elif isinstance(w, list):
            assert type(g) is list and len(g) == len(w), path
            for i, (a, b) in enumerate(zip(w, g)):
                check(a, b, f"{path}/{i}")
        elif isinstance(w, np.ndarray):
            assert type(g) is np.ndarray and g.flags.writeable, path
            assert g.dtype == w.dtype.newbyteorder("=") and g.shape == w.shape, path
            assert g.tobytes() == w.astype(g.dtype).tobytes(), path
        else:
            assert type(g) is type(w) and g == w, path

    check(want, back, "")
    assert back["zero_d"]["f64"].shape == () and back["zero_d"]["f64"].dtype == np.float64
    assert back["tuple"]["1"]["0"].dtype == np.uint16  # flax: tuples as dicts and back["big_endian"].dtype == np.int32
    np.testing.assert_array_equal(back["big_endian"], [0, 1, 2, 3])
    assert back["nan"].view(np.uint32).tolist() == [0x7FC01234, 0xFFFFFFFF, 0x80000000]
    assert type(next(k for k in back if k == "np_key")) is str


def test_old_format_is_refused_with_what_to_do(tmp_path):
    marker = tmp_path / "pwned"
    folder = ckpt.save(tmp_path / "ck", 1, make_tree())
    _plant(folder, pickle.dumps({"w": np.arange(3), "evil": _Evil(marker)}, protocol=4))
    meta = json.loads((folder / "metadata.json").read_text())
    meta["format"] = "jpg-ckpt-1"
    (folder / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(
        CheckpointError, match=r"old format 'jpg-ckpt-1'.*no longer loaded.*forge object pointers.*Retrain"
    ):
        ckpt.restore(tmp_path / "ck", template=make_tree())
    assert not marker.exists()
    meta["format"] = "jpg-ckpt-99"
    (folder / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="unknown format 'jpg-ckpt-99'"):
        ckpt.restore(tmp_path / "ck")


@pytest.mark.parametrize(
    "leaf",
    [
        np.array(["ab"]),
        np.array([b"ab"]),
        np.array([1], "datetime64[s]"),
        np.zeros(2, [("a", "<i4")]),
        np.zeros(2, "V8"),
        jnp.zeros(2, jnp.bfloat16),
    ],
    ids=["str", "bytes", "datetime", "structured", "void", "bfloat16"],
)
def test_save_refuses_dtypes_restore_would_not_load(tmp_path, leaf):
    with pytest.raises(TypeError, match="cannot hold"):
        ckpt.save(tmp_path, 1, {"w": leaf})
    assert ckpt.latest_step(tmp_path) is None


# ------------------------------------------------------------------ saves that keep what they wrote
def test_the_step_just_written_is_never_pruned(tmp_path):
    """A re-run that saves a lower step than a stale one (gsp: step = best epoch + 1) keeps its
    own: on 2c54bda step 4 was deleted and restore returned step 10's tree."""
    ckpt.save(tmp_path, 10, make_tree(seed=10))
    ckpt.save(tmp_path, 4, make_tree(seed=4), keep=1)
    assert ckpt.steps(tmp_path) == [4]
    assert trees_equal(ckpt.restore(tmp_path, template=make_tree()), make_tree(seed=4))
    ckpt.save(tmp_path, 6, make_tree(seed=6), keep=2)
    ckpt.save(tmp_path, 7, make_tree(seed=7), keep=2)
    assert ckpt.steps(tmp_path) == [6, 7]
    ckpt.save(tmp_path, 5, make_tree(seed=5), keep=2)  # 6 and 7 are stale now
    assert ckpt.steps(tmp_path) == [5]


def test_a_symlinked_higher_step_is_removed_not_followed(tmp_path):
    elsewhere = ckpt.save(tmp_path / "other", 30, make_tree(seed=30))
    (tmp_path / "ck").mkdir()
    (tmp_path / "ck" / "30").symlink_to(elsewhere, target_is_directory=True)
    ckpt.save(tmp_path / "ck", 3, make_tree(seed=3), keep=1)
    assert ckpt.steps(tmp_path / "ck") == [3] and not (tmp_path / "ck" / "30").is_symlink()
    assert ckpt.steps(tmp_path / "other") == [30]  # the link's target is untouched


def test_step_folders_are_ascii_digits_only(tmp_path):
    ckpt.save(tmp_path, 2, make_tree(seed=2))
    for name in ("²", "١٢"):  # str.isdigit accepts both; int() of the first raises
        (tmp_path / name).mkdir()
        for f in ("state.pkl", "metadata.json"):
            (tmp_path / name / f).write_bytes((tmp_path / "2" / f).read_bytes())
    assert ckpt.steps(tmp_path) == [2] and ckpt.latest_step(tmp_path) == 2


def test_overwriting_a_step_swaps_in_one_rename(tmp_path):
    ckpt.save(tmp_path, 3, make_tree(seed=1))
    assert ckpt._exchange(tmp_path / "3", tmp_path / "3") in (True, False)  # callable here
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    (a / "x").touch()
    assert ckpt._exchange(a, b), "Linux has renameat2(RENAME_EXCHANGE)"
    assert (b / "x").exists() and not (a / "x").exists()
    ckpt.save(tmp_path, 3, make_tree(seed=2))
    assert trees_equal(ckpt.restore(tmp_path, template=make_tree()), make_tree(seed=2))
    assert not list(tmp_path.glob(".tmp-*"))


def test_a_kill_between_the_fallbacks_two_renames_loses_no_checkpoint(tmp_path):
    """Where there is no atomic exchange, an overwrite moves the old step aside, then the new
    one in: killed in between, the old one comes back (on 2c54bda latest_step was None, and the
    next save left only its own step)."""
    old = make_tree(seed=1)
    ckpt.save(tmp_path, 30, old)
    script = textwrap.dedent(
        f"""
        import os
        import numpy as np
        from jpg import ckpt
        ckpt._exchange = lambda a, b: False
        real, n = os.replace, []
        def dying(a, b):
            real(a, b)
            n.append(1)
            if len(n) == 1:  # the old step moved aside, the new one not yet in: killed
                os._exit(9)
        ckpt.os.replace = dying
        ckpt.save({str(tmp_path)!r}, 30, {{"w": np.ones(3)}})
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=120)
    assert proc.returncode == 9, proc.stderr.decode()
    assert ckpt.latest_step(tmp_path) == 30
    assert trees_equal(ckpt.restore(tmp_path, template=old), old)
    ckpt.save(tmp_path, 31, make_tree(seed=31), keep=2)
    assert ckpt.steps(tmp_path) == [30, 31] and not list(tmp_path.glob(".tmp-*"))


def test_a_save_leaves_another_live_processs_temporary_folder_alone(tmp_path):
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
        theirs = tmp_path / f".tmp-5-abcdef12-{live.pid}"
        stale = tmp_path / f".tmp-5-abcdef12-{int(dead.stdout)}"
        theirs.mkdir(parents=True), stale.mkdir()
        ckpt.save(tmp_path, 6, make_tree(seed=6))
        assert theirs.is_dir(), "another live process's save in progress was deleted"
        assert not stale.exists(), "a dead process's leftover was kept"
    finally:
        live.kill()


# ------------------------------------------------------------------ bounded decoding (child processes)
_BOUNDED_CHILD = textwrap.dedent(
    """
    import resource, sys, time
    from jpg import ckpt
    folder = sys.argv[1]
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t = time.perf_counter()
    try:
        exec(sys.argv[2])
    except ckpt.CheckpointError as e:
        what, why = "REFUSED", str(e)
    else:
        what, why = "LOADED", ""
    grew = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    print(what, round(time.perf_counter() - t, 3), round(grew, 1), why)
    """
)


def _bounded(folder, code="ckpt.restore(folder)", setup=""):
    proc = subprocess.run(
        [sys.executable, "-c", setup + _BOUNDED_CHILD, str(folder), code], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    what, seconds, mib, *why = proc.stdout.split(maxsplit=3)
    return what, float(seconds), float(mib), " ".join(why)


def _shared_bytes_payload(n_arrays: int, size: int) -> bytes:
    """Like a real save, but every array's data is the same bytes object (pickle memoizes it)."""
    raw = b"\x00" * size
    tree = {f"k{i}": (ckpt._ARRAY, "uint8", [size], raw) for i in range(n_arrays)}
    return pickle.dumps(tree, protocol=4)


def test_one_bytes_object_named_many_times_is_refused_without_the_copies(tmp_path):
    """Under 1 MB naming one 200 kB bytes object from 5,000 arrays asks for 1 GB of copies (a
    swapped policy payload of this kind once grew 1,053 MiB before it was refused); refused
    with little memory."""
    payload = _shared_bytes_payload(5_000, 200_000)
    assert len(payload) < 1_200_000
    folder = ckpt.save(tmp_path / "ck", 1, {"w": np.zeros(2, np.float32)})
    _plant(folder, payload)
    what, seconds, mib, why = _bounded(tmp_path / "ck")
    assert what == "REFUSED" and seconds < 2 and mib < 100, (what, seconds, mib, why)
    assert "add up to more than" in why


def test_int_keys_that_hash_alike_are_refused_before_insertion(tmp_path):
    """40,000 int keys all hashing alike (519 kB) took 12.6 s on 2c54bda; refused in ms now."""
    step = (1 << 61) - 1  # hash(k * step) == 0 for every k: one bucket
    keys = [k * step for k in range(1, 40_001)]
    body = io.BytesIO()
    body.write(b"\x80\x04}(")
    for k in keys:
        raw = k.to_bytes((k.bit_length() + 8) // 8, "little", signed=True)
        body.write(b"\x8a" + bytes([len(raw)]) + raw + b"K\x00")  # LONG1 key, BININT1 0
    body.write(b"u.")
    payload = body.getvalue()
    assert len(payload) > 400_000
    folder = ckpt.save(tmp_path / "ck", 1, {"w": np.zeros(2, np.float32)})
    _plant(folder, payload)
    what, seconds, mib, why = _bounded(tmp_path / "ck")
    assert what == "REFUSED" and seconds < 2, (what, seconds, mib, why)
    assert "a key is int" in why


def test_a_10_mb_checkpoint_loads_within_the_targets(tmp_path):
    ckpt.save(tmp_path / "ck", 1, {"w": np.arange(2_500_000, dtype=np.float32)})  # 10 MB
    what, seconds, mib, why = _bounded(tmp_path / "ck")
    assert what == "LOADED" and seconds < 2 and mib < 100 + 10, (what, seconds, mib, why)


def test_the_size_is_compared_before_the_payload_is_read(tmp_path, monkeypatch):
    folder = ckpt.save(tmp_path, 1, {"w": np.zeros(4, np.float32)})
    with open(folder / "state.pkl", "ab") as f:
        f.write(b"\x00" * 1000)
    reads = []
    real = ckpt.Path.read_bytes
    monkeypatch.setattr(ckpt.Path, "read_bytes", lambda p: reads.append(p.name) or real(p))
    with pytest.raises(CheckpointError, match="is 1.* bytes, its metadata.json says"):
        ckpt.restore(tmp_path)
    assert "state.pkl" not in reads


@pytest.mark.parametrize(
    "edit, words",
    [
        (lambda m: m["user"].update(image_shape=[4096, 4096]), "image_shape"),
        (lambda m: m["user"].update(image_shape="64x64"), "image_shape"),
        (lambda m: m["user"].update(eye_height_m="high"), "eye_height_m"),
        (lambda m: m["user"].update(eye_height_m=float("nan")), "eye_height_m"),
        (lambda m: m["user"].update(depth_range_m=[0.6]), "depth_range_m"),
        (lambda m: m["user"].update(depth_range_m=[0.9, 0.1]), "depth_range_m"),
        (lambda m: m["user"].pop("ae"), "'ae'"),
        (lambda m: m["user"].update(ae={"latent_dim": "big"}), "'ae'"),
    ],
)
def test_every_autoencoder_metadata_field_is_checked(tmp_path, edit, words):
    """A bad field is a CheckpointError before anything is sized by it (4096 x 4096 cost
    244 MiB before a refusal on 2c54bda; the others escaped as TypeError, KeyError, ...)."""
    import shutil

    from jpg.predictor import SHIPPED_WEIGHTS, load_autoencoder

    shutil.copytree(SHIPPED_WEIGHTS / "ae", tmp_path / "ae")
    (meta_file,) = (tmp_path / "ae").glob("*/metadata.json")
    meta = json.loads(meta_file.read_text())
    edit(meta)
    meta_file.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=words):
        load_autoencoder(tmp_path / "ae")


@pytest.mark.parametrize(
    "edit, words",
    [
        (lambda m: m["user"].update(calibration={"method": "temperature", "temperature": -1}), "calibration"),
        (lambda m: m["user"].update(calibration={"method": "magic"}), "calibration"),
        (lambda m: m["user"].update(calibration={"method": "isotonic", "x": [0.1], "y": "up"}), "calibration"),
        (lambda m: m["user"].update(gsp=[1, 2]), "'gsp'"),
    ],
)
def test_every_gsp_metadata_field_is_checked(tmp_path, edit, words):
    import shutil

    from jpg.predictor import SHIPPED_WEIGHTS, load_gsp

    for part in ("ae", "gsp"):
        shutil.copytree(SHIPPED_WEIGHTS / part, tmp_path / part)
    (meta_file,) = (tmp_path / "gsp").glob("*/metadata.json")
    meta = json.loads(meta_file.read_text())
    edit(meta)
    meta_file.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=words):
        load_gsp(tmp_path)


@pytest.mark.parametrize(
    "edit, words",
    [
        (lambda u: u["policy"].update(action_frame="sideways"), "action_frame"),
        (lambda u: u["policy"].update(latent_mean="zeros"), "latent_mean"),
        (lambda u: u["policy"].update(latent_std=[0.0] * len(u["policy"]["latent_mean"])), "latent_std"),
        (lambda u: u["policy"].update(uses_p="yes"), "uses_p"),
        (lambda u: u["policy"].pop("agent"), "policy.agent"),
        (lambda u: u.update(has_critic="maybe"), "has_critic"),
    ],
)
def test_every_policy_metadata_field_is_checked(tmp_path, edit, words):
    import shutil

    from jpg import policy
    from jpg.weights import POLICY

    shutil.copytree(POLICY, tmp_path / "p")
    (meta_file,) = (tmp_path / "p").glob("*/metadata.json")
    meta = json.loads(meta_file.read_text())
    edit(meta["user"])
    meta_file.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=words):
        policy.load(tmp_path / "p")


@pytest.mark.parametrize(
    "text, words",
    [
        (b"[" * 100_000 + b"]" * 100_000, "nests too deeply|not valid JSON"),
        (b'{"format": "\xff\xfe"}', "not UTF-8"),
        (b'{"format": "jpg-ckpt-2", "step": 1' + b"1" * 5000 + b"}", "not valid JSON"),
        (b"[1, 2]", "not an object"),
    ],
)
def test_a_malformed_metadata_file_is_a_checkpoint_error(tmp_path, text, words):
    folder = ckpt.save(tmp_path, 1, {"w": np.zeros(2, np.float32)})
    (folder / "metadata.json").write_bytes(text)
    with pytest.raises(CheckpointError, match=words):
        ckpt.metadata(tmp_path)


def test_an_int_of_5000_digits_in_a_shape_is_a_checkpoint_error(tmp_path):
    payload = pickle.dumps({"w": (ckpt._ARRAY, "uint8", [10**5000], b"")}, protocol=4)
    with pytest.raises(CheckpointError, match="shape"):
        ckpt._load(payload)


def test_a_million_empty_lists_are_refused_before_they_are_built(tmp_path):
    """3 MB of a million empty lists took 5.9 s and 269 MB to refuse (built, then walked):
    now the scan stops at its opcode bound, within 1 s and 100 MB."""
    payload = pickle.dumps({"a": [[] for _ in range(1_000_000)]}, protocol=4)
    folder = ckpt.save(tmp_path / "ck", 1, {"w": np.zeros(2, np.float32)})
    _plant(folder, payload)
    what, seconds, mib, why = _bounded(tmp_path / "ck")
    assert what == "REFUSED" and seconds < 1 and mib < 100, (what, seconds, mib, why)
    assert "more than 100,000 pickle opcodes" in why
