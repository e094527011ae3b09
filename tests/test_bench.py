"""The benchmarks' figures: present, consistent with one another, and of what they claim to time.

Timings themselves are the benchmarks' business (python -m jpg.bench), not the tests'.
"""

import ast
import importlib.util
import inspect
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import jpg
from jpg import bench
from jpg.bench import gsp as bench_gsp
from jpg.bench import sac as bench_sac
from jpg.recipe import load_recipe
from tests.conftest import tiny_predictor


def test_env_bench_writes_every_figure(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert bench.main(["env", "--repeats", "3", "--memory-resets", "3", "--no-progress", "--json", str(out)]) == 0
    f = json.loads(out.read_text())["env"]
    for name in ("reset", "push", "grasp"):
        assert f[f"{name}_ms"] > 0 and f[f"{name}_floors"] > 0 and math.isfinite(f[f"{name}_floors"])
        # every primitive ends with an observation, so it costs more than the capture alone
        assert f[f"{name}_ms"] > f["capture_ms"] > 0
    # a floor simulates 240 steps with the scene and captures once: more than one capture
    assert f["floor_ms"] > f["capture_ms"]
    assert f["memory_resets"] == 3 and math.isfinite(f["memory_growth_mb"])
    table = capsys.readouterr().out
    assert "push_floors" in table and "<=0.75" in table and "memory_growth_mb" in table


def test_env_profile_splits_each_primitive_and_leaves_the_physics_as_it_was(capsys):
    """Shares of the primitives' time by part; the arm's moves solve IK, the arm-free settle
    does not; the timers change no bit of what the env does and are gone afterwards."""
    from jpg.bench.env import _CallTimer
    from jpg.sim.env import PushGraspEnv

    f = bench.profile_env(2)
    assert {"reset", "push"} <= set(f) <= {"reset", "push", "grasp"}
    for parts in f.values():
        shares = [v for k, v in parts.items() if k.endswith(" share")]
        assert len(shares) == 5 and all(v >= 0 for v in shares)  # the timers count no call twice
        assert sum(shares) == pytest.approx(1.0)
        assert parts["steps"] > 0 and parts["physics steps share"] > 0.3
    assert f["reset"]["ik_solves"] == 0 and f["push"]["ik_solves"] > 0
    point = {"primitive": 0, "point": np.array([0.3, -0.2, 0.0], np.float32)}
    plain, timed = PushGraspEnv(), PushGraspEnv()
    timer = _CallTimer([timed.world.pb, timed.world.scene_pb])
    timed.world.robot._step = timed.world.pb.stepSimulation
    for env in (plain, timed):
        env.reset(seed=5)
    a, b = plain.step(point)[0], timed.step(point)[0]
    assert all(np.array_equal(a[k], b[k]) for k in a)
    seconds, calls = timer.take()
    assert calls["physics steps"] > 0 and seconds["physics steps"] > 0 and timer.take() == ({}, {})
    timer.uninstall()
    assert "stepSimulation" not in timed.world.pb.__dict__
    plain.close()
    timed.close()
    assert bench.main(["env", "--profile", "--repeats", "1", "--memory-resets", "1", "--no-progress"]) == 0
    table = capsys.readouterr().out
    assert "IK solves/call" in table and "push" in table.split("IK solves/call")[1]


def test_gsp_bench_reports_consistent_figures():
    """Every figure, of small models (the figures' plumbing, not the default model's speed),
    the child process's too."""
    configs = {"ae": {"latent_dim": 8, "channels": [8, 16]}, "gsp": {"hidden": [16]}}
    f = bench_gsp.bench_gsp(3, progress=False, configs=configs)
    ones = {f"one_observation{s}_ms" for s in ("", "_sync", "_spaced", "_spaced_sync", "_jax_client")}
    ones.add("one_observation_spaced_jax_client_ms")
    assert set(f) == {"batch256_ms", "batch256_observations_per_s", *ones}
    # a batch of 256 takes longer than one observation (how much less than 256 single calls
    # is the bench's to report: on a loaded machine the batch loses its second core)
    assert all(0 < f[k] < f["batch256_ms"] for k in ones)
    assert f["batch256_observations_per_s"] == pytest.approx(256_000 / f["batch256_ms"])


def test_sync_dispatch_refuses_once_the_backend_runs():
    """The flag is read when JAX's CPU client starts: setting it later would change nothing,
    so it is refused rather than reported as set (the gsp bench's child sets it first)."""
    import jax.numpy as jnp

    float(jnp.ones(()))  # the backend is running
    with pytest.raises(RuntimeError, match="already started"):
        bench.sync_dispatch()


def test_one_core_pins_before_jax_starts_and_refuses_after():
    """In a fresh interpreter: pinned to the CPU asked for, a CPU it may not use refused
    (nothing pinned), and once JAX's backend runs the call is refused."""
    allowed = sorted(os.sched_getaffinity(0))
    code = (
        "import os, jax.numpy as jnp\n"
        "from jpg import bench\n"
        "try:\n"
        "    bench.one_core(10**6)\n"
        "except ValueError as e:\n"
        "    assert 'not one this process may run on' in str(e)\n"
        f"assert sorted(os.sched_getaffinity(0)) == {allowed}\n"
        f"assert bench.one_core({allowed[-1]}) == {allowed[-1]}\n"
        f"assert os.sched_getaffinity(0) == {{{allowed[-1]}}}\n"
        "float(jnp.ones(()))\n"
        "try:\n"
        "    bench.one_core()\n"
        "except RuntimeError as e:\n"
        "    print('refused:', e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "refused: JAX's backend has already started" in out


def test_torch_reference_ratios_and_a_failing_reference(tmp_path):
    ref = {"gsp_latency_b1": {"ms": 2.0}, "gsp_throughput_b256": {"images_per_s": 1000.0}}
    ref["train_b128"] = {"samples_per_s": 300.0}
    script = tmp_path / "ref.py"
    script.write_text(
        f"import json, sys\nprint('warming up')\nprint(json.dumps({{**{ref!r}, 'argv': sys.argv[1:]}}))\n"
    )
    got = bench.run_torch_reference(sys.executable, script)
    assert got.pop("argv") == []
    assert got == ref
    assert bench.run_torch_reference(sys.executable, script, repeats=7)["argv"] == ["--repeats", "7"]
    results = {
        "gsp": {"one_observation_ms": 0.5, "one_observation_sync_ms": 0.4, "batch256_observations_per_s": 3000.0},
        "ae": {"train_samples_per_s": 450.0},
    }
    bench.torch_ratios(results, got)
    assert results["gsp"]["one_observation_x_torch"] == pytest.approx(4.0)  # 2.0 ms / 0.5 ms
    assert results["gsp"]["one_observation_sync_x_torch"] == pytest.approx(5.0)
    assert results["gsp"]["batch256_x_torch"] == pytest.approx(3.0)
    assert results["ae"]["train_x_torch"] == pytest.approx(1.5)
    assert "x_torch" in bench._table(results) and "NO" not in bench._table(results)  # 4.0 >= 2.5 etc.
    script.write_text("import sys\nsys.exit('no torch here')\n")
    with pytest.raises(RuntimeError, match="no torch here"):
        bench.run_torch_reference(sys.executable, script)
    with pytest.raises(FileNotFoundError, match="--torch-script"):
        bench.run_torch_reference(sys.executable, tmp_path / "missing.py")


def _fake_benches(monkeypatch, ran):
    """Every bench replaced by one that records its name and returns the figures the ratios need."""
    figures = {
        "gsp": {"one_observation_ms": 0.5, "one_observation_sync_ms": 0.4, "batch256_observations_per_s": 3000.0},
        "ae": {"train_samples_per_s": 450.0},
        "sac": {"updates_per_s": 130.0},
    }
    for name in bench.BENCHES:
        monkeypatch.setitem(
            bench.BENCHES,
            name,
            lambda name=name, **kw: ran.append((name, kw["repeats"])) or dict(figures.get(name, {})),
        )


def test_main_runs_the_benches_named_and_the_torch_reference_first(tmp_path, monkeypatch, capsys):
    """Several benches in one sitting, in the order given (``gsp ae``), the reference's JSON read
    and turned into ratios in the table and the JSON; no name: every bench."""
    ran = []
    _fake_benches(monkeypatch, ran)
    ref = {"gsp_latency_b1": {"ms": 2.0}, "gsp_throughput_b256": {"images_per_s": 1000.0}}
    ref["train_b128"] = {"samples_per_s": 300.0}
    script, log = tmp_path / "ref.py", tmp_path / "ref.log"
    script.write_text(
        f"import json, sys\nopen({str(log)!r}, 'w').write(' '.join(sys.argv[1:]))\nprint(json.dumps({ref!r}))\n"
    )
    out = tmp_path / "b.json"
    argv = ["gsp", "ae", "--repeats", "4", "--torch", sys.executable, "--torch-script", str(script), "--json", str(out)]
    assert bench.main(argv) == 0
    assert ran == [("gsp", 4), ("ae", 4)] and log.read_text() == "--repeats 4"
    f = json.loads(out.read_text())
    assert list(f) == ["gsp", "ae"]
    assert f["gsp"]["torch_one_observation_ms"] == 2.0 and f["gsp"]["one_observation_x_torch"] == pytest.approx(4.0)
    assert f["ae"]["train_x_torch"] == pytest.approx(1.5)
    table = capsys.readouterr().out
    assert "one_observation_x_torch" in table and "train_x_torch" in table and table.startswith("# jpg.bench on ")
    ran.clear()
    assert bench.main(["--no-progress"]) == 0
    assert [name for name, _ in ran] == list(bench.BENCHES) == ["env", "collect", "ae", "gsp", "sac"]
    ran.clear()
    assert bench.main(["sac", "all"]) == 0 and [name for name, _ in ran] == list(bench.BENCHES)


def test_the_sbx_reference_runs_first_and_gives_the_sac_ratio(tmp_path, monkeypatch, capsys):
    """``--sbx PYTHON``: its script runs (with --repeats) only when sac is benched, its JSON becomes
    ``sbx_updates_per_s`` and ``updates_x_sbx`` (ours over sbx's, 10 updates per call each)."""
    ran = []
    _fake_benches(monkeypatch, ran)
    script, log = tmp_path / "sbx.py", tmp_path / "sbx.log"
    script.write_text(
        f"import json, sys\nopen({str(log)!r}, 'a').write(' '.join(sys.argv[1:]) + ';')\n"
        "print('compiling')\nprint(json.dumps({'updates_per_s': 100.0, 'updates_per_s_1_per_call': 70.0}))\n"
    )
    out = tmp_path / "b.json"
    assert (
        bench.main(["sac", "--repeats", "6", "--sbx", sys.executable, "--sbx-script", str(script), "--json", str(out)])
        == 0
    )
    f = json.loads(out.read_text())["sac"]
    assert f["sbx_updates_per_s"] == 100.0 and f["updates_x_sbx"] == pytest.approx(1.3)
    assert log.read_text() == "--repeats 6;"
    assert "updates_x_sbx" in capsys.readouterr().out
    assert bench.main(["ae", "--sbx", sys.executable, "--sbx-script", str(script)]) == 0
    assert log.read_text() == "--repeats 6;"  # no sac bench: sbx is not run
    results = {"sac": {"updates_per_s": 110.0}}
    bench.sbx_ratios(results, {"updates_per_s": 100.0})
    assert "NO" in bench._table(results)  # 1.1 < 1.2
    script.write_text("import sys\nsys.exit('no sbx here')\n")
    with pytest.raises(RuntimeError, match="no sbx here"):
        bench.run_sbx_reference(sys.executable, script)
    with pytest.raises(FileNotFoundError, match="--sbx-script"):
        bench.run_sbx_reference(sys.executable, tmp_path / "missing.py")


def test_the_sbx_reference_times_the_sac_benchs_configuration():
    """Its constants are the sac bench's (jpg.bench.sac: [256, 256], observation 129, action 3,
    10,000 transitions) at SACConfig's batch; it imports nothing of jpg."""
    from jpg.sac import SACConfig

    spec = importlib.util.spec_from_file_location("sbx_reference", bench.SBX_SCRIPT)
    ref = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ref)  # imports no sbx or jax: main does
    assert (ref.OBS, ref.ACTION, ref.HIDDEN, ref.TRANSITIONS) == (129, 3, (256, 256), 10_000)
    assert ref.BATCH == SACConfig().batch_size == 256
    src = inspect.getsource(bench.sac._updates)
    assert "SACConfig(hidden=tuple(hidden)), 129, 3)" in src and "10_000" in src
    tree = ast.parse(bench.SBX_SCRIPT.read_text())
    mods = {
        (a.name if isinstance(n, ast.Import) else n.module or "").split(".")[0]
        for n in ast.walk(tree)
        if isinstance(n, ast.Import | ast.ImportFrom)
        for a in n.names
    }
    assert "jpg" not in mods and "sbx" in mods


def test_the_torch_reference_is_the_projects_own_script():
    """The default reference lies inside the repository (jpg/bench/), and nothing of jpg/ points
    outside it; the script imports neither jpg nor torch where jpg could load it (torch only
    inside its functions), and no other module of jpg imports torch."""
    package = Path(jpg.__file__).resolve().parent
    script = bench.TORCH_SCRIPT.resolve()
    assert script.is_file() and script.parent == package / "bench"
    for path in package.rglob("*.py"):
        text = path.read_text()
        assert "shared/ref" not in text and '"shared"' not in text, path
        tree = ast.parse(text)
        top = [n for n in tree.body if isinstance(n, ast.Import | ast.ImportFrom)]
        every = [n for n in ast.walk(tree) if isinstance(n, ast.Import | ast.ImportFrom)]
        names = lambda nodes: {  # noqa: E731
            (a.name if isinstance(n, ast.Import) else n.module or "").split(".")[0] for n in nodes for a in n.names
        }
        if path == script:
            assert not names(every) & {"jpg", "jax", "flax"} and "torch" not in names(top)
            assert "torch" in names(every)
        else:
            assert "torch" not in names(every), path


def _torch_reference_module():
    spec = importlib.util.spec_from_file_location("torch_reference", bench.TORCH_SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # imports no torch: its functions do
    return module


def test_the_torch_reference_builds_our_models_at_the_benchmarks_defaults():
    """The script's constants are the defaults of the models the JAX benchmarks time."""
    from jpg import autoencoder, gsp, predictor

    ref = _torch_reference_module()
    a, g = autoencoder.AEConfig(), gsp.GSPConfig()
    assert ref.CHANNELS == a.channels and ref.LATENT == a.latent_dim and ref.IN_CHANNELS == autoencoder.IN_CHANNELS
    assert (ref.HEIGHT_SCALE_M, ref.ALIGN_ZOOM, ref.MASK_WEIGHT) == (a.height_scale_m, a.align_zoom, a.mask_weight)
    assert a.align_to_target and a.augment and ref.AUX_GSP_WEIGHT == a.aux_gsp_weight > 0
    assert (ref.LEARNING_RATE, ref.WEIGHT_DECAY, ref.TRAIN_BATCH) == (a.learning_rate, a.weight_decay, a.batch_size)
    assert ref.GSP_HIDDEN == g.hidden and ref.GSP_DROPOUT == g.dropout
    defaults = inspect.signature(predictor.random_predictor).parameters
    assert ref.IMAGE == defaults["image_shape"].default and ref.EYE_HEIGHT_M == defaults["eye_height_m"].default
    assert ref.DEPTH_RANGE_M == (0.0, defaults["far_m"].default)
    assert ref.SPACED_MS == bench.SPACED_MS
    for mine, theirs in zip(ref.fake_batch(np, 5), bench._fake_batch(5)):
        np.testing.assert_array_equal(mine, theirs)


def test_the_command_lines_help_runs_without_torch():
    """``python -m jpg.bench --help`` and the reference's ``--help`` (in jpg's venv, no torch)."""
    root = Path(jpg.__file__).resolve().parents[1]
    run = lambda *a: subprocess.run([sys.executable, *a], capture_output=True, text=True, check=True, cwd=root)  # noqa: E731
    out = run("-m", "jpg.bench", "--help").stdout
    for option in ("--json", "--repeats", "--memory-resets", "--no-progress", "--torch", "--torch-script", "--profile"):
        assert option in out
    assert "--sync-dispatch" in out and "--one-core" in out and "torch_reference.py" in out
    out = run(str(bench.TORCH_SCRIPT), "--help").stdout
    assert "--repeats" in out and "--threads" in out


def test_sac_bench_reports_every_figure(monkeypatch):
    """Every figure; the loops' encoder, GSP and agent made small and their chunks short,
    and the timed updates' networks narrower (their cost is the bench's to report, the
    figures' plumbing the test's)."""
    monkeypatch.setattr(bench_sac, "random_predictor", tiny_predictor)
    f = bench_sac.bench_sac(3, progress=False, chunk_ticks=4, loop_hidden=(16, 16), update_hidden=(64, 64))
    assert set(f) == {
        "updates_per_s_1_per_call",
        "updates_per_s",
        "bare_push_ms",
        "loop_updates_per_push",
        "sequential_loop_ms_per_push",
        "sequential_loop_overhead_pct",
        "overlapped_loop_ms_per_push",
        "overlapped_loop_overhead_pct",
        "update_gflop",
        "update_gflop_per_s",
    }
    # at least the two critics' forward products on a batch of 256 (132 -> 64 -> 64 -> 1)
    assert 2 * 256 * 2 * (132 * 64 + 64 * 64 + 64) / 1e9 < f["update_gflop"] < 1
    assert f["update_gflop_per_s"] == pytest.approx(f["update_gflop"] * f["updates_per_s_1_per_call"])
    assert f["loop_updates_per_push"] == load_recipe("train/default.toml").sac.agent.updates_per_step
    for loop in ("sequential", "overlapped"):
        # the env's time is part of the loop's wall time, so the loop adds a non-negative share
        # (how the loop's push compares with the bare push, timed apart, is the bench's to report)
        assert f[f"{loop}_loop_overhead_pct"] >= 0
        assert f[f"{loop}_loop_ms_per_push"] > 0 and f["bare_push_ms"] > 0
    assert f["updates_per_s"] > 0 and f["updates_per_s_1_per_call"] > 0


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="thread_use reads Linux's /proc")
def test_thread_use_counts_the_calling_threads_work_and_sleeps():
    """A call that sleeps once is one wake-up of the calling thread; a call that computes in
    Python is CPU time of the calling thread; neither wakes XLA's pool."""
    sleepy = {g["group"]: g for g in bench.thread_use(lambda: time.sleep(0.001), calls=50)}
    assert 0.9 <= sleepy["calling thread"]["wakeups_per_call"] <= 1.5
    assert sleepy["calling thread"]["wall_us_per_call"] >= 1000
    assert sleepy["calling thread"]["cpu_us_per_call"] < 500  # asleep, not running, for most of the 1 ms
    busy = {g["group"]: g for g in bench.thread_use(lambda: sum(range(20_000)), calls=50)}
    assert busy["calling thread"]["cpu_us_per_call"] > 50
    assert busy["calling thread"]["wakeups_per_call"] < 0.5
    assert busy.get("XLA pool", {"cpu_us_per_call": 0.0})["cpu_us_per_call"] < 20
    assert sum(g["threads"] for g in busy.values()) == len(os.listdir("/proc/self/task"))


def test_gsp_profile_names_the_predictors_kernels(monkeypatch):
    monkeypatch.setattr(bench_gsp, "random_predictor", tiny_predictor)
    events = dict(bench.profile_gsp(calls=20, top=100))
    assert events and all(us > 0 for us in events.values())
    assert any(name.startswith("dot") for name in events)  # XLA's matrix products are in it
    assert not any(name.startswith("$profiler") for name in events)


def test_ae_profile_names_the_update_and_the_views_ops_with_their_shapes(monkeypatch):
    """Each event is looked up in its program's HLO: the update's products and the view's
    sampling are among the largest (narrow layers here, so the test is quick)."""
    from jpg import autoencoder as ae
    from jpg.bench import ae as bench_ae_module

    def tiny(batch=128):
        cfg = ae.AEConfig(batch_size=batch, channels=(4, 4, 8, 8), latent_dim=8)
        model, tx = ae.make_model(cfg, (64, 64)), ae.make_optimizer(cfg, 10)
        return ae.init_state(cfg, model, tx), ae.make_train_step(cfg, model, tx, eye_height_m=0.6)

    monkeypatch.setattr(bench_ae_module, "_step", tiny)
    rows = bench.profile_ae(steps=2, top=200)
    assert rows and all(ms > 0 for ms, *_ in rows)
    origins = " ".join(origin for *_, origin in rows)
    assert "jit(update)" in origins and "jit(prepare)" in origins
    assert any(shape.startswith("f32[") for _, _, shape, _ in rows)


def test_json_that_cannot_be_written_fails_before_any_benchmark(tmp_path, monkeypatch, capsys):
    from jpg import bench

    ran = []
    monkeypatch.setitem(bench.BENCHES, "env", lambda **kw: ran.append(1) or {})
    assert bench.main(["env", "--json", str(tmp_path / "no" / "such" / "dir" / "x.json")]) == 2
    assert not ran and "--json" in capsys.readouterr().err
