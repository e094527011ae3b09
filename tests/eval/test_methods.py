"""jpg.eval.methods: the registry, the built-in methods, and a plugin registered from outside jpg/."""

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from jpg.config import ConfigError, from_dict
from jpg.eval import methods
from jpg.eval.episodes import Run, Worker
from jpg.recipe import EvalConfig, Recipe

PLUGIN = Path(__file__).resolve().parents[2] / "experiments" / "ours_resample.py"


def test_the_registry_says_how_each_table_i_method_behaves():
    assert methods.TABLE_I == (
        "ours",
        "heuristic_gsp",
        "random_gsp",
        "sac_no_gsp_gated",
        "heuristic",
        "sac_no_gsp",
        "direct",
    )
    gated = [m for m in methods.TABLE_I if methods.get(m).gated]
    assert gated == ["ours", "heuristic_gsp", "random_gsp", "sac_no_gsp_gated"]
    assert {m: methods.get(m).policy for m in methods.TABLE_I if methods.get(m).policy} == {
        "ours": "ours",
        "sac_no_gsp_gated": "sac_no_gsp",
        "sac_no_gsp": "sac_no_gsp",
    }
    assert [m for m in methods.TABLE_I if not methods.get(m).pushes] == ["direct"]
    cfg = EvalConfig(heuristic_below_top_m=0.02)
    assert methods.get("heuristic").settings(cfg) == {"heuristic_below_top_m": 0.02}
    assert methods.get("ours").settings(cfg) == {} == methods.get("direct").settings(cfg)
    # the budgets follow the registry: gated methods get gated_max_pushes
    cfg = EvalConfig(max_pushes=5, gated_max_pushes=8)
    assert [cfg.pushes(m) for m in methods.TABLE_I] == [8, 8, 8, 8, 5, 5, 5]
    assert EvalConfig(max_pushes=5).pushes("ours") == 5


def test_register_refuses_clashes_and_unknown_names_are_clear():
    with pytest.raises(KeyError, match="unknown method 'oracle'; expected one of ours, heuristic_gsp"):
        methods.get("oracle")
    with pytest.raises(ValueError, match="registered already"):
        methods.register(methods.Method("ours", lambda w, r, s: None))
    with pytest.raises(ValueError, match="an identifier"):
        methods.register(methods.Method("ours-seed1", lambda w, r, s: None))
    # a recipe naming a method nobody registered loads (a plugin may register it later), and is
    # refused where the methods are used
    from jpg.recipe import check_methods

    later = from_dict(Recipe, {"eval": {"methods": ["ours", "ours_critic"]}})
    with pytest.raises(ConfigError, match="eval.methods names 'ours_critic'; expected registered methods"):
        check_methods(later)
    with pytest.raises(ConfigError, match="a method's name is an identifier"):
        from_dict(Recipe, {"eval": {"methods": ["ours", "ours-critic"]}})
    with pytest.raises(ConfigError, match="lists a method twice"):
        from_dict(Recipe, {"eval": {"methods": ["ours", "ours"]}})


def test_random_gsp_points_depend_on_the_scene_only(smoke_workdir):
    recipe = from_dict(Recipe, json.loads((smoke_workdir / "recipe.json").read_text()))
    worker = Worker(smoke_workdir, recipe)
    try:
        rnd = methods.get("random_gsp")
        push = rnd.start(worker.context(rnd, None, 7))
        a = [push({}, {}, None, 0.1)[0] for _ in range(3)]
        again = rnd.start(worker.context(rnd, None, 7))
        assert all(np.array_equal(x, again({}, {}, None, 0.9)[0]) for x in a)  # P does not matter
        other = rnd.start(worker.context(rnd, None, 8))({}, {}, None, 0.1)[0]
        assert not np.array_equal(a[0], other) and a[0].dtype == np.float32 and np.all(np.abs(a[0]) <= 1)
    finally:
        worker.close()


def test_a_plugin_outside_jpg_adds_a_method(smoke_workdir, tmp_path):
    """experiments/ours_resample.py registers through the public registry: ours, except a
    sampled action after a push that moved P by less than STILL_P. Nothing in jpg/ names it."""
    methods.load_plugin(str(PLUGIN))
    methods.load_plugin(str(PLUGIN))  # twice: nothing new
    m = methods.get("ours_resample")
    assert m.gated and m.policy == "ours" and methods.names()[-1] == "ours_resample"
    assert str(PLUGIN) in methods.plugins()
    assert not any("ours_resample" in p.read_text() for p in (PLUGIN.parents[1] / "jpg").rglob("*.py"))

    work = tmp_path / "w"
    shutil.copytree(smoke_workdir, work, ignore=shutil.ignore_patterns("data", "eval"))
    recipe = from_dict(Recipe, json.loads((work / "recipe.json").read_text()))
    worker = Worker(work, recipe)
    seed = recipe.seeds.validation[0]
    run = Run("ours_resample", "ours_resample", "ours")
    try:
        pol, actor = worker.policy("ours")
        obs, _ = worker.env.reset(seed=seed)
        z = worker.predictor.encode(obs["rgb"], obs["depth"], obs["mask"])
        greedy = pol.greedy(actor)(z, 0.2, obs["mask"], obs["depth"])
        push = m.start(worker.context(m, "ours", seed))
        a0, e0 = push(obs, {}, z, 0.2)
        a1, e1 = push(obs, {}, z, 0.2)  # P where it was: a sample
        a2, e2 = push(obs, {}, z, 0.5)  # P moved: the mean again
        np.testing.assert_array_equal(a0, greedy)
        np.testing.assert_array_equal(a2, pol.greedy(actor)(z, 0.5, obs["mask"], obs["depth"]))  # ours sees P
        assert (e0, e1, e2) == ({"resampled": False}, {"resampled": True}, {"resampled": False})
        assert np.abs(a1 - greedy).max() > 1e-3 and np.all(np.abs(a1) <= 1)
        # a whole episode: the record carries the plugin's extras, one per push
        rec = worker.episode(run, seed, tau=0.99, max_pushes=3)
        assert len(rec["extras"]["resampled"]) == rec["pushes"] and rec["method"] == "ours_resample"
        assert rec == worker.episode(run, seed, tau=0.99, max_pushes=3)  # keys from the scene: deterministic
    finally:
        worker.close()
    assert replace(recipe.eval, methods=("ours", "ours_resample")).pushes("ours_resample") == recipe.eval.pushes("ours")


def test_no_module_outside_the_registry_names_a_method():
    """How a Table I method behaves is said in jpg/eval/methods.py alone: no other module of
    jpg/ holds a method's name as a string, and so none can branch on one. The trained
    policies' run names (jpg.recipe.POLICIES: a method names its policy through ``policy=``)
    are not method names there; the one exception is the weights card's line against
    heuristic_gsp, a sentence of a report, not a behaviour."""
    import ast

    from jpg.recipe import POLICIES

    root = Path(methods.__file__).resolve().parents[1]
    names = set(methods.names()) - set(POLICIES)
    allowed = {("weights/__init__.py", "heuristic_gsp")}
    found = []
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root).as_posix()
        if rel == "eval/methods.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Constant) and node.value in names and (rel, node.value) not in allowed:
                found.append(f"jpg/{rel}:{node.lineno}: {node.value!r}")
    assert names >= {"heuristic_gsp", "random_gsp", "sac_no_gsp_gated", "heuristic", "direct"}
    assert found == []


def test_a_method_reads_the_simulator_only_when_it_declares_it(smoke_workdir):
    """A method's start gets a narrow Context; ``ctx.sim`` (the env) only with
    ``privileged=True``, and the report marks such a method."""
    from jpg.eval import report

    def peek(ctx):
        target = ctx.sim.world  # simulator state beyond the observation
        return lambda obs, info, z, p: (np.zeros(3, np.float32), {"blocks": len(target.blocks)})

    recipe = from_dict(Recipe, json.loads((smoke_workdir / "recipe.json").read_text()))
    worker = Worker(smoke_workdir, recipe)
    try:
        plain, marked = _unregistered("peek_plain", peek), _unregistered("peek_marked", peek, privileged=True)
        ctx = worker.context(plain, None, 5)
        assert ctx.seed == 5 and ctx.eval == recipe.eval and ctx.scene is worker.env.cfg and ctx.sac_run is None
        with pytest.raises(
            PermissionError, match=r"'peek_plain' read the simulator \(ctx.sim.world\).*privileged=True"
        ):
            plain.start(ctx)
        assert worker.context(marked, None, 5).sim is worker.env
        worker.env.reset(seed=recipe.seeds.validation[0])
        _, extras = marked.start(worker.context(marked, None, 5))({}, {}, None, 0.1)
        assert extras["blocks"] == len(worker.env.world.blocks)
    finally:
        worker.close()
    row = {"tcr": 0.5, "gsr": 0.5, "apc": 1.0, "psr": 0.5, "episodes": 2}
    row["ci"] = {k: [0.0, 1.0] for k in ("tcr", "gsr", "apc", "psr")}
    text = report.table({"methods": {"ours": row, "heuristic": row}, "privileged": ["heuristic"], "seeds": [1, 2]})
    assert "| ours | heuristic (privileged) |" in text and "Privileged: heuristic read simulator state" in text
    assert "(privileged)" not in report.table({"methods": {"ours": row}, "seeds": [1, 2]})


def _unregistered(name, start, **kw):  # a Method of the test's own, not in the registry
    return methods.Method(name, start, gated=True, **kw)


def test_the_oracle_diagnostic_tries_each_push_and_puts_the_episode_back(smoke_workdir, tmp_path, monkeypatch):
    """experiments/oracle.py (privileged): the P it predicts for the push it chose is the P the
    episode then sees (the replay is faithful), and it is no lower than the heuristic point's."""
    import importlib.util

    monkeypatch.setattr(methods, "_REGISTRY", dict(methods._REGISTRY))  # its registration ends with the test
    path = PLUGIN.parent / "oracle.py"
    spec = importlib.util.spec_from_file_location("oracle_under_test", path)
    oracle = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(oracle)
    assert methods.get("oracle_push").privileged and methods.get("oracle_push").gated
    monkeypatch.setattr(oracle, "CANDIDATES", 3)  # 3 uniform points and the heuristic's: the test's time

    work = tmp_path / "w"
    shutil.copytree(smoke_workdir, work, ignore=shutil.ignore_patterns("data", "eval"))
    monkeypatch.setenv("JPG_ORACLE_WORKDIR", str(work))
    recipe = from_dict(Recipe, json.loads((work / "recipe.json").read_text()))
    worker = Worker(work, recipe)
    try:
        seed = recipe.seeds.validation[0]
        rec = worker.episode(Run("oracle_push", "oracle_push"), seed, tau=1.01, max_pushes=2)
        ex = rec["extras"]
        assert rec["pushes"] == 2 and len(ex["p_try"]) == 2
        if not rec["out_of_workspace"]:
            assert ex["p_try"] == rec["p"][1:]  # bit for bit: the episode pushed where it tried
        assert all(a >= b for a, b in zip(ex["p_try"], ex["p_heuristic"]))
        assert all(0 <= c <= 3 for c in ex["chosen"])
    finally:
        worker.close()
