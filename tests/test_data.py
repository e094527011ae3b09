import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import replace

import numpy as np
import pytest

from jpg import data
from jpg.data import CollectConfig, DataError
from jpg.executor import Executor, RunConfig

CFG = CollectConfig(num_attempts=12, shard_size=4, push_share=0.5, max_pushes=2)


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    data.collect(CFG, d, progress=False)
    return d


def test_manifest_and_shards(collected):
    m = data.read_manifest(collected)
    assert m["counts"]["attempts"] == 12 and len(m["shards"]) == 3
    assert m["counts"]["successes"] + m["counts"]["failures"] == 12
    assert m["seeds"] == {"first": CFG.first_seed, "count": 12}
    assert len(m["scene_hash"]) == 16
    d = data.load(collected)
    assert d["rgb"].shape == (12, 64, 64, 3) and d["rgb"].dtype == np.uint8
    assert d["depth"].dtype == np.float32 and d["mask"].dtype == np.uint8
    np.testing.assert_array_equal(d["seed"], CFG.first_seed + np.arange(12))
    assert m["counts"]["successes"] == int(d["label"].sum())
    assert set(np.unique(d["pushes"])) <= {0, 1, 2} and d["pushes"].max() > 0
    # the recorded observation is the scene before the grasp: the target is in view
    assert (d["mask"].reshape(12, -1).sum(1) > 0).mean() > 0.5


def test_same_seeds_same_data_whatever_the_workers(collected, tmp_path):
    with Executor(RunConfig(workers=1)) as one:
        data.collect(CFG, tmp_path, progress=False, executor=one)
    a, b = data.load(collected), data.load(tmp_path)
    for k in data.ARRAYS:
        np.testing.assert_array_equal(a[k], b[k])
    # the shards are the same bytes, not only the same arrays
    assert [e["sha256"] for e in data.read_manifest(tmp_path)["shards"]] == [
        e["sha256"] for e in data.read_manifest(collected)["shards"]
    ]


def test_splits_are_disjoint_by_seed(collected):
    seeds = {s: set(data.load(collected, s)["seed"].tolist()) for s in data.SPLITS}
    assert sum(len(v) for v in seeds.values()) == 12
    assert not (seeds["train"] & seeds["val"]) and not (seeds["train"] & seeds["test"])
    big = [data.split_of(s) for s in range(20000)]
    assert abs(big.count("test") / 20000 - 0.10) < 0.01 and abs(big.count("val") / 20000 - 0.10) < 0.01
    with pytest.raises(ValueError, match="split must be one of"):
        data.load(collected, "training")


def test_truncated_or_corrupt_shard_is_named(collected, tmp_path):
    import shutil

    d = tmp_path / "copy"
    shutil.copytree(collected, d)
    shard = d / "shard_00001.npz"
    raw = shard.read_bytes()
    shard.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DataError, match="shard_00001.npz is truncated"):
        data.load(d)
    flipped = bytearray(raw)
    flipped[len(raw) // 2] ^= 0xFF
    shard.write_bytes(bytes(flipped))
    with pytest.raises(DataError, match="shard_00001.npz is corrupt"):
        data.load(d)
    # collect again: the damaged shard is collected anew, the others are kept
    kept = (d / "shard_00000.npz").stat().st_mtime_ns
    data.collect(CFG, d, progress=False)
    assert (d / "shard_00000.npz").stat().st_mtime_ns == kept
    np.testing.assert_array_equal(data.load(d)["label"], data.load(collected)["label"])


def test_growing_the_data_set_keeps_the_finished_shards(collected, tmp_path):
    small = replace(CFG, num_attempts=8)
    data.collect(small, tmp_path, progress=False)
    first = (tmp_path / "shard_00000.npz").stat().st_mtime_ns
    data.collect(CFG, tmp_path, progress=False)
    assert (tmp_path / "shard_00000.npz").stat().st_mtime_ns == first
    np.testing.assert_array_equal(data.load(tmp_path)["rgb"], data.load(collected)["rgb"])


def test_other_settings_in_the_same_directory_are_refused(collected):
    with pytest.raises(DataError, match="collect.push_share"):
        data.collect(replace(CFG, push_share=0.9), collected, progress=False)
    manifest = json.loads((collected / "manifest.json").read_text())
    manifest_hash = manifest["scene_hash"]
    try:
        manifest["scene_hash"] = "0" * 16
        (collected / "manifest.json").write_text(json.dumps(manifest))
        with pytest.raises(DataError, match="another scene hash"):
            data.collect(CFG, collected, progress=False)
    finally:
        manifest["scene_hash"] = manifest_hash
        (collected / "manifest.json").write_text(json.dumps(manifest))


def test_ctrl_c_then_resume_equals_one_run(collected, tmp_path):
    script = textwrap.dedent(
        f"""
        import signal
        from jpg.data import CollectConfig, collect
        if __name__ == "__main__":
            # Ctrl-C as at a terminal, even when the tests run in the background (which ignores SIGINT)
            signal.signal(signal.SIGINT, signal.default_int_handler)
            collect(CollectConfig(num_attempts=12, shard_size=1, push_share=0.5, max_pushes=2),
                    {str(tmp_path)!r}, progress=False)
        """
    )
    path = tmp_path / "run.py"
    path.write_text(script)
    proc = subprocess.Popen([sys.executable, str(path)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline:  # stop it once the first shard is in the manifest
        m = tmp_path / "manifest.json"
        if m.is_file() and json.loads(m.read_text())["shards"]:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGINT)
    proc.wait(timeout=60)
    assert data.read_manifest(tmp_path)["counts"]["attempts"] < 12  # one-attempt shards: stopped well before the end
    data.collect(replace(CFG, shard_size=1), tmp_path, progress=False)
    a, b = data.load(collected), data.load(tmp_path)
    for k in data.ARRAYS:
        np.testing.assert_array_equal(a[k], b[k])


def test_missing_data_set():
    with pytest.raises(DataError, match="manifest.json is missing"):
        data.load("/nonexistent/jpg-data")


# ------------------------------------------------------------ a second round: pushes of a policy
class _Recorder:
    """An env that records the push points it is given."""

    def __init__(self, env):
        self.env, self.points = env, []

    def reset(self, **kw):
        return self.env.reset(**kw)

    def step(self, action):
        if action["primitive"] == 0:
            self.points.append(np.asarray(action["point"]).copy())
        return self.env.step(action)


def test_policy_share_pushes_where_the_pusher_points(env):
    cfg = CollectConfig(push_share=1.0, max_pushes=2, policy_share=1.0, policy_run="unused")
    seen = []

    def pusher(obs):
        seen.append(obs["mask"].sum())
        return np.array([0.5, -0.5, 0.0], np.float32)

    rec_env = _Recorder(env)
    rec = data.attempt(rec_env, 1000003, cfg, pusher)
    assert rec["policy"] == 1 and rec["pushes"] >= 1
    assert len(seen) == len(rec_env.points) >= rec["pushes"]  # more when a push ended the episode (replayed)
    for p in rec_env.points:
        np.testing.assert_array_equal(p, [0.5, -0.5, 0.0])
    with pytest.raises(ValueError, match="no pusher was given"):
        data.attempt(env, 1000003, cfg)
    # without a policy share, the same seed pushes at its random points, and says so
    plain = _Recorder(env)
    rec0 = data.attempt(plain, 1000003, replace(cfg, policy_share=0.0))
    assert rec0["policy"] == 0 and len(plain.points) >= rec0["pushes"] >= 1
    assert not np.allclose(plain.points[0], [0.5, -0.5, 0.0])


def test_second_round_collects_with_a_trained_run_policy(smoke_workdir, tmp_path, env):
    from jpg import policy as policy_lib

    cfg = CollectConfig(
        num_attempts=6, shard_size=3, push_share=1.0, max_pushes=2, policy_run=str(smoke_workdir), policy_share=0.5
    )
    with Executor(RunConfig(workers=1)) as one:
        data.collect(cfg, tmp_path / "round2", progress=False, executor=one)
    got = data.load(tmp_path / "round2")
    by_policy = got["policy"].astype(bool)
    assert by_policy.any() and not by_policy.all()
    m = data.read_manifest(tmp_path / "round2")
    assert m["policy"]["run"] == str(smoke_workdir.resolve()) and len(m["policy"]["sha256"]) == 64
    assert "pushed by the policy of" in data.summary(tmp_path / "round2")
    # the attempts without the policy are those of a run without it, bit for bit
    plain = replace(cfg, policy_share=0.0)
    for i in np.flatnonzero(~by_policy):
        rec = data.attempt(env, int(got["seed"][i]), plain)
        for k in ("rgb", "depth", "mask", "label", "pushes"):
            np.testing.assert_array_equal(got[k][i], rec[k])
    # the others are what the trained policy does on that scene (here, in this process)
    push = policy_lib.pusher(smoke_workdir)
    i = int(np.flatnonzero(by_policy)[0])
    rec = data.attempt(env, int(got["seed"][i]), cfg, push)
    np.testing.assert_array_equal(got["rgb"][i], rec["rgb"])
    assert rec["pushes"] == got["pushes"][i]
    random_pushed = data.attempt(env, int(got["seed"][i]), plain)
    assert not np.array_equal(random_pushed["rgb"], rec["rgb"])
    # continuing it without the policy, or with another one, is refused
    with pytest.raises(DataError, match="collect.policy_share = 0.5, now 0.0"):
        data.collect(replace(plain, num_attempts=9), tmp_path / "round2", progress=False)
    manifest = json.loads((tmp_path / "round2" / "manifest.json").read_text())
    manifest["policy"]["sha256"] = "0" * 64  # as if the run's policy had been trained again since
    (tmp_path / "round2" / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DataError, match="pushes of another policy"):
        data.collect(replace(cfg, num_attempts=9), tmp_path / "round2", progress=False)


def test_second_round_needs_a_trained_run(tmp_path):
    from jpg.config import ConfigError
    from jpg.recipe import Recipe, check

    with pytest.raises(DataError, match="has no trained autoencoder"):
        data.collect(replace(CFG, policy_share=0.5, policy_run=str(tmp_path)), tmp_path / "d", progress=False)
    with pytest.raises(DataError, match="needs collect.policy_run"):
        data.policy_files(replace(CFG, policy_share=0.5))
    with pytest.raises(ConfigError, match="'collect.policy_run' is empty"):
        check(Recipe(collect=replace(CFG, policy_share=0.5)))
    with pytest.raises(ConfigError, match="this run's own workdir"):
        check(Recipe(collect=replace(CFG, policy_share=0.5, policy_run=str(tmp_path))), workdir=tmp_path)


def test_shards_written_before_the_policy_column_read_as_random_pushes(collected, tmp_path):
    import shutil

    d = tmp_path / "old"
    shutil.copytree(collected, d)
    manifest = data.read_manifest(d)
    for entry in manifest["shards"]:  # rewrite each shard without the "policy" array, as older code did
        path = d / entry["file"]
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files if k != "policy"}
        np.savez_compressed(path, **arrays)
        raw = path.read_bytes()
        entry["bytes"] = len(raw)
        entry["sha256"] = hashlib.sha256(raw).hexdigest()
    (d / "manifest.json").write_text(json.dumps(manifest))
    old, new = data.load(d), data.load(collected)
    assert old["policy"].dtype == np.uint8 and not old["policy"].any()
    np.testing.assert_array_equal(old["rgb"], new["rgb"])


# ------------------------------------------------------------------ shards and manifests that say what they hold
def _rehash(d, manifest, entry, raw):
    (d / entry["file"]).write_bytes(raw)
    entry["bytes"], entry["sha256"] = len(raw), hashlib.sha256(raw).hexdigest()
    (d / "manifest.json").write_text(json.dumps(manifest))


def test_a_zip_bomb_shard_is_refused_before_it_is_decompressed(collected, tmp_path):
    """A shard whose depth declares 2,000 attempts of zeros: a small file that inflates to
    gigabytes (0.64 MB grew data.load by 1,250 MiB on 2c54bda). Refused from its header."""
    import io
    import shutil
    import tracemalloc
    import zipfile

    d = tmp_path / "d"
    shutil.copytree(collected, d)
    manifest = data.read_manifest(d)
    entry = manifest["shards"][0]
    with np.load(d / entry["file"]) as z:
        arrays = {k: z[k] for k in z.files}
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for k, v in arrays.items():
            with zf.open(f"{k}.npy", "w", force_zip64=True) as f:
                if k == "depth":
                    np.lib.format.write_array(f, np.zeros((2000, *v.shape[1:]), v.dtype))
                else:
                    np.lib.format.write_array(f, v)
    raw = buf.getvalue()
    assert len(raw) < 2_000_000
    _rehash(d, manifest, entry, raw)
    tracemalloc.start()
    try:
        with pytest.raises(DataError, match=r"depth has shape \(2000"):
            data.load(d)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 50 << 20, peak


def test_a_shard_of_another_camera_is_refused(collected, tmp_path):
    import shutil

    d = tmp_path / "d"
    shutil.copytree(collected, d)
    manifest = data.read_manifest(d)
    h, w = manifest["camera"]
    manifest["camera"] = [h * 2, w]
    (d / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DataError, match=f"of {h * 2} x {w} images"):
        data.load(d)


@pytest.mark.parametrize(
    "edit, words",
    [
        (lambda m: m["shards"][0].update(file="../outside/x.npz"), "shard_NNNNN.npz"),
        (lambda m: m["shards"][0].update(file="/etc/passwd"), "shard_NNNNN.npz"),
        (lambda m: m["shards"][0].pop("count"), "'count'"),
        (lambda m: m["shards"][0].update(sha256=5), "'sha256'"),
        (lambda m: m.update(shards={"a": 1}), "'shards' is not a list"),
        (lambda m: m.pop("collect"), "'collect'"),
        (lambda m: m.update(camera="big"), "'camera'"),
    ],
)
def test_a_malformed_manifest_is_a_data_error(collected, tmp_path, edit, words):
    import shutil

    d = tmp_path / "d"
    shutil.copytree(collected, d)
    manifest = json.loads((d / "manifest.json").read_text())
    edit(manifest)
    (d / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DataError, match=words):
        data.load(d)


def test_a_smaller_collect_drops_the_shards_past_it(collected, tmp_path):
    """On 2c54bda the manifest said the new count of seeds and the counts the old one, and
    data.load returned every old attempt."""
    import shutil

    d = tmp_path / "d"
    shutil.copytree(collected, d)
    fewer = replace(CFG, num_attempts=8)  # 2 of the 3 shards
    m = data.collect(fewer, d, progress=False)
    assert m["counts"]["attempts"] == 8 and len(m["shards"]) == 2
    assert len(data.load(d)["label"]) == 8 and not (d / "shard_00002.npz").exists()
