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
        from jpg.data import CollectConfig, collect
        if __name__ == "__main__":
            collect(CollectConfig(num_attempts=12, shard_size=4, push_share=0.5, max_pushes=2),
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
    assert data.read_manifest(tmp_path)["counts"]["attempts"] < 12
    data.collect(CFG, tmp_path, progress=False)
    a, b = data.load(collected), data.load(tmp_path)
    for k in data.ARRAYS:
        np.testing.assert_array_equal(a[k], b[k])


def test_missing_data_set():
    with pytest.raises(DataError, match="manifest.json is missing"):
        data.load("/nonexistent/jpg-data")
