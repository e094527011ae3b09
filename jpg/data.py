"""Labelled grasp attempts: the ``collect`` stage and the data set it leaves.

Each attempt starts from a fresh scene with its own seed. With probability
``push_share`` it first gets 1 to ``max_pushes`` random pushes (so that post-push
scenes are in the data); the observation just before the grasp is recorded, the grasp
is executed, and its outcome is the label. All randomness of attempt ``i`` comes from
its scene seed, so the data do not depend on how attempts are spread over workers.

A second round of data (``policy_run``, ``policy_share``): a share of the pushed
attempts push where a finished run's trained ``ours`` policy points (its mean action,
seeing that run's own autoencoder and GSP), so that the GSP also learns from the states
the pusher visits, not only from random pushes. The other attempts are exactly those of
a recipe without it (same seeds, same bits). The manifest records the policy's run and
the sha256 of its files, and a collection is never continued with another policy.

On disk (``DIR``)::

    manifest.json          counts, label balance, the scene config's hash, seeds, shards
    shard_00000.npz        compressed: rgb (n,H,W,3) uint8, depth (n,H,W) float32,
    shard_00001.npz        mask (n,H,W) uint8, label (n,) uint8, seed (n,) int64,
    ...                    pushes (n,) uint8, policy (n,) uint8 (1: pushed by the policy)

A shard is written to a temporary file and renamed, then entered in the manifest
with its sha256; a stopped collection continues with the shards not in the manifest.
Reading checks every shard's size and sha256: a truncated or corrupt shard is named
in an error, never silently read.

Splits are by scene seed (one seed, one scene, one attempt): ``split_of(seed)`` is a
fixed hash of the seed, so no scene is in two splits and a split never changes when
the data set grows.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import re
import tempfile
import zipfile
from pathlib import Path

import numpy as np

import jpg
from jpg import files as files_lib
from jpg.config import config_hash, to_dict
from jpg.configs import CollectConfig
from jpg.executor import Executor, pack, unpack
from jpg.progress import bar as progress_bar
from jpg.sim.config import load_scene, resolve_scene

MANIFEST = "manifest.json"
FORMAT_VERSION = 1
SPLITS = ("train", "val", "test")
ARRAYS = ("rgb", "depth", "mask", "label", "seed", "pushes", "policy")
OPTIONAL = {"policy": np.uint8}  # absent from shards written before it existed: read as zeros


class DataError(RuntimeError):
    """A data directory that cannot be read as it is (corrupt shard, other config, ...)."""


def split_of(seed: int, val_percent: int = 10, test_percent: int = 10) -> str:
    """The split ("train", "val" or "test") of a scene seed: a fixed hash of the seed."""
    h = int.from_bytes(hashlib.sha256(f"jpg-split-{int(seed)}".encode()).digest()[:8], "little") % 100
    if h < test_percent:
        return "test"
    if h < test_percent + val_percent:
        return "val"
    return "train"


# --------------------------------------------------------------------- one attempt
def attempt(env, seed: int, cfg: CollectConfig, pusher=None) -> dict:
    """One labelled grasp attempt on the scene of ``seed``.

    The pushes are random points in the push box, or, for a share ``cfg.policy_share`` of
    the pushed attempts, ``pusher(obs)``'s (a trained policy, :func:`jpg.policy.pusher`;
    required then). If a push sends the target out of the workspace (the episode ends
    without a grasp), the scene is replayed from its seed with only the pushes before
    that one, so that every seed yields one attempt.
    """
    rng = np.random.default_rng([int(seed), 7])
    n_push = int(rng.integers(1, cfg.max_pushes + 1)) if rng.random() < cfg.push_share else 0
    points = rng.uniform(-1.0, 1.0, size=(n_push, 3)).astype(np.float32)
    by_policy = n_push > 0 and rng.random() < cfg.policy_share  # drawn last: the rest is as without it
    if by_policy and pusher is None:
        raise ValueError(f"attempt {seed} pushes with the policy (collect.policy_share > 0), but no pusher was given")
    while True:
        obs, _ = env.reset(seed=int(seed))
        done_at = None
        for k in range(n_push):
            point = np.asarray(pusher(obs), np.float32) if by_policy else points[k]
            obs, _, terminated, truncated, _ = env.step({"primitive": 0, "point": point})
            if terminated or truncated:
                done_at = k
                break
        if done_at is None:
            break
        n_push = done_at  # replay without the push that ended the episode
    _, _, _, _, info = env.step({"primitive": 1, "point": np.zeros(3, np.float32)})
    return {
        "rgb": obs["rgb"],
        "depth": obs["depth"],
        "mask": obs["mask"],
        "label": np.uint8(info["grasp_success"]),
        "seed": np.int64(seed),
        "pushes": np.uint8(n_push),
        "policy": np.uint8(by_policy),
    }


# ------------------------------------------------------------------------ shards
def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def shard_bytes(records: list[dict]) -> bytes:
    """``records`` as the bytes of one compressed shard (an ``.npz``), the same bytes for the
    same records whenever and wherever they are made (the zip entries carry a fixed date)."""
    arrays = {k: np.stack([r[k] for r in records]) for k in ARRAYS}
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(arr), allow_pickle=False)
    return buf.getvalue()


def write_shard(path: Path, data: bytes) -> dict:
    """Write one shard's bytes (:func:`shard_bytes`) atomically; return its manifest entry."""
    files_lib.write_bytes(path, data)
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        labels, seeds = z["label"], z["seed"]
    return {
        "file": path.name,
        "count": len(labels),
        "positives": int(labels.sum()),
        "first_seed": int(seeds[0]),
        "bytes": len(data),
        "sha256": hashlib.sha256(data).hexdigest(),
    }


_SHARD_FILE = re.compile(r"shard_[0-9]{5}\.npz")  # what _shard_name writes, and nothing else
_IMAGE_ARRAYS = {"rgb": 4, "depth": 3, "mask": 3}  # name -> ndim: (count, H, W[, 3])
MAX_IMAGE_SIDE = 1024


def _check_members(path: Path, entry: dict, camera) -> None:
    """Refuse a shard whose arrays are not what its manifest entry and the camera say, from
    the npy headers alone, before anything is decompressed: a small shard can otherwise
    declare (and inflate to) gigabytes."""
    n = entry["count"]
    hw = None if camera is None else tuple(camera)
    with zipfile.ZipFile(path) as zf:
        infos = zf.infolist()
        allowed = {f"{a}.npy" for a in ARRAYS}
        names = [i.filename for i in infos]
        if len(set(names)) != len(names) or not set(names) <= allowed:
            raise DataError(f"shard {path} holds members {sorted(names)[:10]}; expected some of {sorted(allowed)}")
        for info in infos:
            name = info.filename[: -len(".npy")]
            with zf.open(info) as f:
                version = np.lib.format.read_magic(f)
                read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                shape, _, dtype = read(f, max_header_size=1 << 12)
                header = f.tell()
            if dtype.hasobject or dtype.kind not in "biuf":
                raise DataError(f"shard {path}: {name} has dtype {dtype}, not numbers")
            ok = len(shape) == _IMAGE_ARRAYS.get(name, 1) and shape[0] == n
            if ok and name in _IMAGE_ARRAYS:
                side = shape[1:3]
                ok = side == hw if hw is not None else all(0 < s <= MAX_IMAGE_SIDE for s in side)
                ok = ok and (name != "rgb" or shape[3] == 3)
            if not ok:
                raise DataError(
                    f"shard {path}: {name} has shape {shape}; expected {n} attempts"
                    + (f" of {hw[0]} x {hw[1]} images" if hw is not None and name in _IMAGE_ARRAYS else "")
                )
            if info.file_size != header + math.prod(shape) * dtype.itemsize:
                raise DataError(f"shard {path}: {name} inflates to {info.file_size} bytes, not what its header says")


def read_shard(directory: Path, entry: dict, camera=None) -> dict[str, np.ndarray]:
    """Read one shard, checking it against its manifest entry (and ``camera``'s ``(H, W)``,
    when known) before decompressing it; raise DataError naming it."""
    path = Path(directory) / entry["file"]
    if not path.is_file():
        raise DataError(f"shard {path} is listed in the manifest but missing")
    size = path.stat().st_size
    if size != entry["bytes"]:
        raise DataError(f"shard {path} is truncated or altered: {size} bytes, the manifest says {entry['bytes']}")
    if _sha256(path) != entry["sha256"]:
        raise DataError(f"shard {path} is corrupt: its sha256 does not match the manifest")
    try:
        _check_members(path, entry, camera)
    except DataError:
        raise
    except Exception as e:  # not a zip, a bad npy header, ...
        raise DataError(f"shard {path} cannot be read: {e}") from None
    try:
        with np.load(path, allow_pickle=False) as z:
            n = len(z["label"])
            arrays = {k: z[k] if k in z.files or k not in OPTIONAL else np.zeros(n, OPTIONAL[k]) for k in ARRAYS}
    except Exception as e:  # a shard that hashes right but will not parse: written wrong
        raise DataError(f"shard {path} cannot be read: {e}") from None
    if any(len(a) != entry["count"] for a in arrays.values()):
        raise DataError(f"shard {path} holds other counts than the manifest's {entry['count']}")
    return arrays


def read_manifest(directory: str | Path) -> dict:
    path = Path(directory) / MANIFEST
    if not path.is_file():
        raise DataError(f"no data set in {directory}: {MANIFEST} is missing (run the collect stage)")
    try:
        manifest = json.loads(path.read_bytes().decode("utf-8"))
    except (ValueError, RecursionError) as e:  # bad JSON or UTF-8, huge ints, deep nesting
        raise DataError(f"{path} is not valid JSON: {str(e)[:200]}") from None
    _check_manifest(manifest, path)
    return manifest


def _check_manifest(m, path: Path) -> None:
    """A manifest's structure, every field that reading uses: a bad one is a DataError."""

    def bad(what: str):
        raise DataError(f"{path} is malformed: {what}")

    if type(m) is not dict:
        bad(f"it holds {type(m).__name__}, not an object")
    c = m.get("collect")
    if type(c) is not dict or any(
        type(c.get(k)) is not int or not 0 <= c[k] <= 100 for k in ("val_percent", "test_percent")
    ):
        bad("'collect' lacks val_percent and test_percent (ints in [0, 100])")
    cam = m.get("camera")
    if cam is not None and not (
        type(cam) is list and len(cam) == 2 and all(type(s) is int and 0 < s <= MAX_IMAGE_SIDE for s in cam)
    ):
        bad(f"'camera' is {str(cam)[:50]}; expected [height, width]")
    shards = m.get("shards")
    if type(shards) is not list:
        bad("'shards' is not a list")
    for e in shards:
        if type(e) is not dict:
            bad("a shard entry is not an object")
        f = e.get("file")
        if type(f) is not str or not _SHARD_FILE.fullmatch(f):
            bad(f"a shard's file is {str(f)[:80]!r}; expected shard_NNNNN.npz in the data folder")
        for k in ("count", "positives", "first_seed", "bytes"):
            if type(e.get(k)) is not int or e[k] < 0:
                bad(f"shard {f}: {k!r} is not a non-negative int")
        if type(e.get("sha256")) is not str or not re.fullmatch(r"[0-9a-f]{64}", e["sha256"]):
            bad(f"shard {f}: 'sha256' is not a sha256")


def _write_manifest(directory: Path, manifest: dict) -> None:
    entries = manifest["shards"]
    total = sum(e["count"] for e in entries)
    pos = sum(e["positives"] for e in entries)
    manifest["counts"] = {"attempts": total, "successes": pos, "failures": total - pos}
    manifest["label_balance"] = pos / total if total else None
    files_lib.write_bytes(directory / MANIFEST, json.dumps(manifest, indent=1).encode())


def _shard_name(index: int) -> str:
    return f"shard_{index:05d}.npz"


# ------------------------------------------------------------------- collection
_worker_env = None
_worker_pusher = None
_worker_tmp = None


def _worker_init(scene_path: str, policy_files: dict[str, bytes] | None = None) -> None:
    global _worker_env, _worker_pusher, _worker_tmp
    import gymnasium as gym

    _worker_env = gym.make(jpg.ENV_ID, scene=scene_path).unwrapped
    if policy_files:  # the policy's run, as the driver packed it (workers may not share its disk)
        from jpg import policy as policy_lib

        _worker_tmp = tempfile.TemporaryDirectory(prefix="jpg-collect-")
        _worker_pusher = policy_lib.pusher(unpack(policy_files, _worker_tmp.name))


def _collect_shard(args) -> tuple[int, bytes]:
    """One shard's attempts, as shard bytes (the driver writes them)."""
    index, seeds, cfg = args
    _worker_env.rebuild()  # the shard is the same whatever this worker collected before
    return index, shard_bytes([attempt(_worker_env, s, cfg, _worker_pusher) for s in seeds])


def policy_files(cfg: CollectConfig) -> tuple[dict[str, bytes] | None, dict | None]:
    """``(files, record)``: what the workers need of ``cfg.policy_run`` (its autoencoder,
    GSP and ``ours`` policy, :func:`jpg.executor.pack`) and the manifest's record of it
    (path and sha256 of those files); ``(None, None)`` without a policy share."""
    if cfg.policy_share == 0:
        return None, None
    if not cfg.policy_run:
        raise DataError("collect.policy_share > 0 needs collect.policy_run: a finished python -m jpg.train workdir")
    from jpg.workdir import Workdir

    wd = Workdir(Path(cfg.policy_run).resolve())
    for what, path in (("autoencoder", wd.ae), ("GSP", wd.gsp), ("ours policy", wd.sac("ours").policy)):
        if not path.is_dir():
            raise DataError(
                f"collect.policy_run = {cfg.policy_run!r}: {path} is missing, so it has no trained {what}; "
                "expected the workdir of a python -m jpg.train run whose sac stage finished"
            )
    files = pack(wd.root, [wd.ae, wd.gsp, wd.sac("ours").policy])
    h = hashlib.sha256()
    for rel in sorted(files):
        h.update(rel.encode() + b"\0" + hashlib.sha256(files[rel]).digest())
    return files, {"run": str(wd.root), "sha256": h.hexdigest()}


def collect(
    cfg: CollectConfig, directory: str | Path, scene_cfg=None, progress: bool = True, executor: Executor | None = None
) -> dict:
    """Collect ``cfg.num_attempts`` attempts into ``directory``; continue a stopped run.

    Returns the manifest. Shards already in the manifest (and intact) are kept; a shard
    listed but damaged is collected again, with a warning. The shards are made by
    ``executor``'s workers (default: a local pool, one process per CPU) and written here.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    files_lib.remove_stale(directory, ".*.tmp-*")  # left by a collection that was stopped (not a live one's)
    scene_path = str(resolve_scene(cfg.scene))
    scene_cfg = scene_cfg or load_scene(scene_path)
    files, policy = policy_files(cfg)
    plan = {
        "format": FORMAT_VERSION,
        "scene": cfg.scene,
        "scene_hash": config_hash(scene_cfg),
        "camera": [scene_cfg.camera.height, scene_cfg.camera.width],  # what every image must be
        "collect": to_dict(cfg),
        "policy": policy,
    }
    if (directory / MANIFEST).is_file():
        manifest = read_manifest(directory)
        for key in ("format", "scene_hash"):
            if manifest.get(key) != plan[key]:
                raise DataError(
                    f"{directory} holds data collected with another {key.replace('_', ' ')} "
                    f"({manifest.get(key)!r}, now {plan[key]!r}); use a new directory"
                )
        old = manifest.get("collect", {})
        keys = ("shard_size", "push_share", "max_pushes", "first_seed", "val_percent", "test_percent", "policy_share")
        for key in keys:
            if old.get(key, getattr(CollectConfig, key)) != getattr(cfg, key):
                raise DataError(
                    f"{directory} was collected with collect.{key} = {old.get(key)!r}, now {getattr(cfg, key)!r}; "
                    "use a new directory"
                )
        old_sha = (manifest.get("policy") or {}).get("sha256")
        if old_sha != (policy or {}).get("sha256"):
            raise DataError(
                f"{directory} was collected with pushes of another policy (files' sha256 {old_sha}, now "
                f"{(policy or {}).get('sha256')}, collect.policy_run = {cfg.policy_run!r}); use a new directory"
            )
    else:
        manifest = {**plan, "shards": []}
    manifest["collect"] = to_dict(cfg)
    manifest["camera"] = plan["camera"]
    manifest["seeds"] = {"first": cfg.first_seed, "count": cfg.num_attempts}

    done: dict[int, dict] = {}
    for entry in manifest["shards"]:
        path = directory / entry["file"]
        if path.is_file() and path.stat().st_size == entry["bytes"] and _sha256(path) == entry["sha256"]:
            done[int(entry["file"][len("shard_") : -len(".npz")])] = entry
        else:
            print(f"warning: shard {path} is missing, truncated or corrupt; collecting it again")
    n_shards = -(-cfg.num_attempts // cfg.shard_size)
    for k in [k for k in done if k >= n_shards]:  # a smaller num_attempts: the shards past it go
        (directory / done.pop(k)["file"]).unlink(missing_ok=True)
    todo = []
    for k in range(n_shards):
        start = k * cfg.shard_size
        count = min(cfg.shard_size, cfg.num_attempts - start)
        if k in done and done[k]["count"] == count:
            continue
        done.pop(k, None)
        todo.append((k, [cfg.first_seed + start + j for j in range(count)], cfg))
    manifest["shards"] = [done[k] for k in sorted(done)]
    _write_manifest(directory, manifest)
    if not todo:
        return manifest

    total = sum(len(t[1]) for t in todo)
    bar = progress_bar(total=total, desc="collect: grasp attempts", unit="grasp", progress=progress, smoothing=0.05)
    own = executor is None
    executor = Executor() if own else executor
    try:
        # shards come back as bytes, in any order; each is written, then listed, at once
        for index, data in executor.map(_collect_shard, todo, _worker_init, (scene_path, files), ordered=False):
            done[index] = write_shard(directory / _shard_name(index), data)
            manifest["shards"] = [done[k] for k in sorted(done)]
            _write_manifest(directory, manifest)
            bar.update(done[index]["count"])
    finally:
        if own:
            executor.close()
    bar.close()
    return manifest


# ----------------------------------------------------------------------- reading
def load(directory: str | Path, split: str | None = None, progress: bool = False) -> dict[str, np.ndarray]:
    """All attempts of ``directory`` (or one split), every shard verified.

    Returns ``{"rgb", "depth", "mask", "label", "seed", "pushes"}`` with a leading
    attempt axis, in seed order.
    """
    if split is not None and split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS} or None, got {split!r}")
    directory = Path(directory)
    manifest = read_manifest(directory)
    c = manifest["collect"]
    parts = {k: [] for k in ARRAYS}
    for entry in progress_bar(manifest["shards"], desc="load shards", progress=progress):
        arrays = read_shard(directory, entry, manifest.get("camera"))
        if split is not None:
            keep = np.array([split_of(s, c["val_percent"], c["test_percent"]) == split for s in arrays["seed"]])
            arrays = {k: v[keep] for k, v in arrays.items()}
        for k in ARRAYS:
            parts[k].append(arrays[k])
    if not manifest["shards"]:
        raise DataError(f"{directory} holds no shards yet")
    return {k: np.concatenate(v) for k, v in parts.items()}


def summary(directory: str | Path) -> str:
    m = read_manifest(directory)
    c = m["counts"]
    text = (
        f"{c['attempts']} attempts in {len(m['shards'])} shards, {c['successes']} successes "
        f"({100 * (m['label_balance'] or 0):.1f}%), scene {m['scene']} ({m['scene_hash']})"
    )
    if m.get("policy"):
        share = m["collect"]["policy_share"]
        text += f"; a share {share} of the pushed attempts pushed by the policy of {m['policy']['run']}"
    return text
