"""The push policy's checkpoint (actor, critic) and acting on the critic (ours_critic, ours_or_heuristic)."""

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jpg import ckpt, evaluate
from jpg import policy as policy_lib
from jpg.sac import SACConfig


def _policy_and_state(seed=0, uses_p=True):
    pol = policy_lib.Policy.create(
        SACConfig(hidden=(32, 32), seed=seed), uses_p, "world", False, np.zeros(8), np.ones(8)
    )
    return pol, pol.agent.init(jax.random.PRNGKey(seed))


def _q(pol, critic, z, p, a):
    obs = pol.features(jnp.asarray(z, jnp.float32), jnp.float32(p))
    return float(pol.agent.critic_net.apply({"params": critic}, obs[None], jnp.asarray(a)[None]).min())


def test_best_of_picks_the_candidate_the_critic_scores_highest():
    pol, state = _policy_and_state()
    z, mask = np.linspace(-1, 1, 8).astype(np.float32), np.zeros((8, 8), bool)
    key = jax.random.PRNGKey(3)
    act = pol.best_of(state.actor, state.critic, n=256)
    a = act(z, 0.3, mask, key)
    assert a.shape == (3,) and np.all(np.abs(a) <= 1)
    np.testing.assert_array_equal(a, act(z, 0.3, mask, key))  # the same key, the same push
    mean = np.asarray(pol.greedy(state.actor)(z, 0.3, mask))
    assert not np.allclose(a, mean)  # 256 samples: a random critic prefers one of them to the mean
    assert _q(pol, state.critic, z, 0.3, a) > _q(pol, state.critic, z, 0.3, mean)
    # against fresh samples from the actor: the chosen one beats nearly all (it is the best of 256)
    mu, log_std = pol.agent.dist(state.actor, pol.features(jnp.asarray(z), jnp.float32(0.3)))
    fresh = jnp.tanh(mu + jnp.exp(log_std) * jax.random.normal(jax.random.PRNGKey(9), (200, 3)))
    beaten = np.mean([_q(pol, state.critic, z, 0.3, f) <= _q(pol, state.critic, z, 0.3, a) for f in fresh])
    assert beaten > 0.95
    # one candidate besides the mean: best_of is then the better of the two
    one = pol.best_of(state.actor, state.critic, n=1)(z, 0.3, mask, key)
    assert _q(pol, state.critic, z, 0.3, one) >= _q(pol, state.critic, z, 0.3, mean)
    with pytest.raises(ValueError, match="n >= 1"):
        pol.best_of(state.actor, state.critic, n=0)


def test_from_world_inverts_to_world_and_judge_scores_in_the_policys_frame():
    # a turned frame (the target action frame of an aligned autoencoder)
    pol = policy_lib.Policy.create(SACConfig(hidden=(32, 32)), True, "target", True, np.zeros(8), np.ones(8))
    state = pol.agent.init(jax.random.PRNGKey(1))
    rng = np.random.default_rng(0)
    a = rng.uniform(-0.7, 0.7, (50, 3)).astype(np.float32)  # inside the turned box: no clipping either way
    for theta in (0.0, 0.4, -1.2, 2.9):
        back = pol.from_world(pol.to_world(jnp.asarray(a), jnp.float32(theta)), jnp.float32(theta))
        np.testing.assert_allclose(np.asarray(back), a, atol=1e-6)
    corner = pol.from_world(jnp.asarray([[1.0, 1.0, 1.0]]), jnp.float32(np.pi / 4))
    assert np.all(np.abs(np.asarray(corner)) <= 1.0)  # a corner of the world's box, clipped into the policy's
    # judge: the critic's min(Q1, Q2) of the mean action, then of each point in the policy's frame
    z = np.linspace(-1, 1, 8).astype(np.float32)
    mask = np.zeros((16, 16), bool)
    for i in range(3, 13):  # a long diagonal target: a frame turned away from the world's
        mask[i, i - 1 : i + 2] = True
    theta = pol.frame(jnp.asarray(mask))
    assert abs(float(theta)) > 0.1
    pts = rng.uniform(-0.6, 0.6, (3, 3)).astype(np.float32)
    q = pol.judge(state.actor, state.critic)(z, 0.3, mask, pts)
    assert q.shape == (4,) and q.dtype == np.float32
    mean = pol.agent.act(state.actor, pol.features(jnp.asarray(z), jnp.float32(0.3)), None)
    assert q[0] == pytest.approx(_q(pol, state.critic, z, 0.3, mean), abs=1e-5)
    for i, w in enumerate(pts):
        in_frame = pol.from_world(jnp.asarray(w), theta)
        assert q[i + 1] == pytest.approx(_q(pol, state.critic, z, 0.3, in_frame), abs=1e-5)
        assert q[i + 1] != pytest.approx(_q(pol, state.critic, z, 0.3, w), abs=1e-5)  # not the world's frame


def test_critic_saved_loaded_and_attached_from_a_training_checkpoint(tmp_path):
    pol, state = _policy_and_state()
    policy_lib.save(tmp_path / "with", pol, state.actor, 7, critic=state.critic)
    got = policy_lib.load_critic(tmp_path / "with")
    jax.tree_util.tree_map(np.testing.assert_array_equal, got, jax.device_get(state.critic))
    _, actor = policy_lib.load(tmp_path / "with")  # the actor loads as before
    jax.tree_util.tree_map(np.testing.assert_array_equal, actor, jax.device_get(state.actor))

    # a policy saved with its actor only, and its run's training checkpoint
    policy_lib.save(tmp_path / "old", pol, state.actor, 7, {"env_steps": 70})
    with pytest.raises(ckpt.CheckpointError, match="actor only"):
        policy_lib.load_critic(tmp_path / "old")
    ckpt.save(tmp_path / "train", 7, {"carry": {"sac": jax.device_get(state)}}, {})
    assert policy_lib.attach_critic(tmp_path / "old", tmp_path / "train")
    jax.tree_util.tree_map(np.testing.assert_array_equal, policy_lib.load_critic(tmp_path / "old"), got)
    assert ckpt.metadata(tmp_path / "old")["user"]["env_steps"] == 70  # the rest of the metadata kept
    assert ckpt.steps(tmp_path / "old") == [8]  # written as the next step, the old one removed after
    assert not policy_lib.attach_critic(tmp_path / "old", tmp_path / "train")  # already there

    # a training checkpoint of another run (another actor) is refused, and nothing is written
    _, other = _policy_and_state(seed=1)
    policy_lib.save(tmp_path / "old2", pol, state.actor, 7)
    ckpt.save(tmp_path / "train2", 7, {"carry": {"sac": jax.device_get(other)}}, {})
    with pytest.raises(ckpt.CheckpointError, match="another actor"):
        policy_lib.attach_critic(tmp_path / "old2", tmp_path / "train2")
    assert not ckpt.metadata(tmp_path / "old2")["user"]["has_critic"]
    with pytest.raises(FileNotFoundError, match="no SAC training checkpoint"):
        policy_lib.attach_critic(tmp_path / "old2", tmp_path / "nothing")


def test_method_names_map_to_their_sac_runs():
    from dataclasses import replace

    from jpg.recipe import Recipe, policy_run, trained_policy

    recipe = replace(Recipe(), training_seeds=(0, 7))
    assert evaluate._runs_of(recipe, "ours_critic") == ["ours_critic", "ours_critic-seed7"]
    assert evaluate._runs_of(recipe, "ours") == ["ours", "ours-seed7"]
    assert evaluate._runs_of(recipe, "heuristic") == ["heuristic", "heuristic"]
    assert [policy_run(n) for n in ("ours_critic", "ours_critic-seed7", "sac_no_gsp-seed7")] == [
        "ours",
        "ours-seed7",
        "sac_no_gsp-seed7",
    ]
    assert trained_policy("random_gsp") is None and trained_policy("ours_critic-seed7") == "ours"


def test_validation_sweep_alone(smoke_workdir, tmp_path, capsys):
    """python -m jpg.evaluate --sweep: ours at every tau on validation scenes; no test scene runs."""
    work = tmp_path / "w"
    shutil.copytree(smoke_workdir, work, ignore=shutil.ignore_patterns("data"))
    (work / "eval" / "episodes.jsonl").unlink()
    out = tmp_path / "sweep.json"
    assert evaluate.main(["--workdir", str(work), "--sweep", "--scenes", "3", "--no-progress", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    recipe = json.loads((work / "recipe.json").read_text())
    taus = sorted(set(recipe["eval"]["sweep_taus"]) | {recipe["eval"]["tau_threshold"]})
    sweep = json.loads(out.read_text())["sweep"]
    assert [q["tau"] for q in sweep] == taus
    assert (
        f"picks tau = {evaluate.choose_tau(sweep, recipe['eval']['tau_rule'], recipe['eval']['tau_threshold']):g}"
        in text
    )
    eps = [json.loads(x) for x in (work / "eval" / "episodes.jsonl").read_text().splitlines()]
    first = recipe["seeds"]["validation"][0]
    assert sorted({e["seed"] for e in eps}) == [first, first + 1, first + 2]
    assert len(eps) == 3 * len(taus) * len(recipe["training_seeds"])
    by_tau = {t: [e for e in eps if e["tau"] == t] for t in taus}
    assert sweep[0]["tcr"] == np.mean([e["grasp_success"] for e in by_tau[taus[0]]])
    assert evaluate.main(["--workdir", str(work), "--sweep", "--scenes", "0"]) == 2

    # two runs, paired by validation scene at their own taus: a copy of the same run ties
    twin = tmp_path / "twin"
    shutil.copytree(work, twin)
    argv = ["--workdir", str(work), "--sweep", "--scenes", "3", "--no-progress", "--against", str(twin)]
    assert evaluate.main([*argv, "--json", str(out)]) == 0
    res = json.loads(out.read_text())["against"]
    assert res["a"]["tau"] == res["b"]["tau"] and res["diff"] == 0.0 and res["tcr"]["a"] == res["tcr"]["b"]
    assert [d["n"] for d in res["per_seed"]] == [3] * len(recipe["training_seeds"])
    assert all(d["mcnemar_p"] == 1.0 for d in res["per_seed"])
    assert "mean over seeds: +0.0 points" in capsys.readouterr().out
    # other validation scenes cannot be paired
    shifted = json.loads((twin / "recipe.json").read_text())
    shifted["seeds"]["validation"][0] += 1
    (twin / "recipe.json").write_text(json.dumps(shifted))
    assert evaluate.main(argv) == 2
    assert "must share their validation scenes" in capsys.readouterr().err
    assert evaluate.main(["--workdir", str(work), "--against", str(twin)]) == 2


def test_gated_push_budget_on_validation(smoke_workdir, tmp_path, capsys):
    """eval.gated_max_pushes is the budget of the gated methods only, beyond the scene's own
    cap; --sweep --gated-max-pushes N --against the same workdir compares two budgets, and an
    episode that ended within the smaller budget is the same under the larger one."""
    from jpg.config import from_dict
    from jpg.recipe import EvalConfig, Recipe
    from jpg.sim.config import load_scene

    cfg = EvalConfig(max_pushes=5, gated_max_pushes=8)
    assert [cfg.pushes(m) for m in ("ours", "ours-seed2", "ours_critic", "heuristic_gsp", "random_gsp")] == [8] * 5
    assert [cfg.pushes(m) for m in ("heuristic", "sac_no_gsp-seed1", "direct")] == [5] * 3
    assert EvalConfig(max_pushes=5).pushes("ours") == 5

    work = tmp_path / "w"
    shutil.copytree(smoke_workdir, work, ignore=shutil.ignore_patterns("data"))
    recipe = from_dict(Recipe, json.loads((work / "recipe.json").read_text()))
    small, big = recipe.eval.max_pushes, load_scene(recipe.collect.scene).max_pushes + 1  # beyond the scene's cap
    out = tmp_path / "budget.json"
    argv = ["--workdir", str(work), "--sweep", "--scenes", "2", "--no-progress", "--against", str(work)]
    png = tmp_path / "frontier.png"
    assert evaluate.main([*argv, "--gated-max-pushes", str(big), "--json", str(out), "--plot", str(png)]) == 0
    text = capsys.readouterr().out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = json.loads(out.read_text())["against"]
    assert (res["a"]["gated_max_pushes"], res["b"]["gated_max_pushes"]) == (big, small)
    assert f"at most {big} pushes) against ours of" in text and "--against" in text
    eps = [json.loads(x) for x in (work / "eval" / "episodes.jsonl").read_text().splitlines()]
    ours = {(e["seed"], e["tau"], e["max_pushes"]): e for e in eps if e["method"] == "ours"}
    longer = [e for (s, t, n), e in ours.items() if n == big]
    assert longer and all(len(e["points"]) <= big for e in longer)
    assert max(len(e["points"]) for e in longer) == big  # past the scene's cap: the eval's env allows it
    for e in longer:
        short = ours[(e["seed"], e["tau"], small)]
        if len(short["points"]) < small or short["p"][-1] >= e["tau"] or short["out_of_workspace"]:
            assert (e["points"], e["p"], e["grasp_success"]) == (short["points"], short["p"], short["grasp_success"])
        else:  # the smaller budget ran out: the larger one goes on from the same pushes
            assert e["points"][:small] == short["points"] and e["p"][: small + 1] == short["p"]
    assert evaluate.main(["--workdir", str(work), "--plot", str(png)]) == 2
    assert "--plot works on sweeps: give --sweep too" in capsys.readouterr().err
    assert evaluate.main([*argv, "--gated-max-pushes", "51"]) == 2
    assert "--gated-max-pushes must be in [0, 50], got 51" in capsys.readouterr().err


def test_compare_on_validation_scenes(smoke_workdir, tmp_path, capsys):
    """python -m jpg.evaluate: ours against ours_critic on validation scenes only, paired."""
    work = tmp_path / "w"
    shutil.copytree(smoke_workdir, work, ignore=shutil.ignore_patterns("data"))
    pol_dir = work / "ckpt" / "policy" / "ours"
    pol, actor = policy_lib.load(pol_dir)
    critic = policy_lib.load_critic(pol_dir)  # the trained run kept its critic
    shutil.rmtree(pol_dir)
    policy_lib.save(pol_dir, pol, actor, 5)  # as a run saved before critics were kept
    out = tmp_path / "cmp.json"
    argv = ["--workdir", str(work), "--methods", "ours,ours_critic,random_gsp", "--scenes", "2", "--no-progress"]
    assert evaluate.main([*argv, "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "ours - ours_critic" in text and "ours - random_gsp" in text
    assert "copied the critic of ours" in text  # from the SAC run's training checkpoint
    jax.tree_util.tree_map(np.testing.assert_array_equal, policy_lib.load_critic(pol_dir), critic)
    res = json.loads(out.read_text())
    recipe = json.loads((work / "recipe.json").read_text())
    first = recipe["seeds"]["validation"][0]
    assert res["scenes"] == [first, first + 1] and res["block"] == "validation"
    assert res["tau"] == json.loads((work / "eval" / "results.json").read_text())["tau"]["value"]
    table = res["per_seed"][0]
    assert {m: v["episodes"] for m, v in table["methods"].items()} == {"ours": 2, "ours_critic": 2, "random_gsp": 2}
    assert table["paired"]["ours_critic"]["n"] == 2
    eps = [json.loads(x) for x in (work / "eval" / "episodes.jsonl").read_text().splitlines()]
    critic_eps = [e for e in eps if e["method"] == "ours_critic"]
    assert sorted(e["seed"] for e in critic_eps) == [first, first + 1]
    test_block = range(recipe["seeds"]["test"][0], recipe["seeds"]["test"][1] + 1)
    assert not any(e["seed"] in test_block for e in critic_eps)
    assert all(e["critic_candidates"] == 64 for e in critic_eps)
    # another number of candidates runs its own episodes; ours' are reused from the cache
    assert evaluate.main([*argv, "--candidates", "4", "--methods", "ours,ours_critic"]) == 0
    eps = [json.loads(x) for x in (work / "eval" / "episodes.jsonl").read_text().splitlines()]
    assert sorted(e.get("critic_candidates") for e in eps if e["method"] == "ours_critic") == [4, 4, 64, 64]
    ours_here = [e for e in eps if e["method"] == "ours" and e["tau"] == res["tau"] and first <= e["seed"] <= first + 1]
    assert len(ours_here) == 2

    # the worker's ours_critic acts by Policy.best_of on the run's critic, ours by the mean action
    from jpg.config import from_dict
    from jpg.recipe import Recipe

    recipe_obj = from_dict(Recipe, recipe)
    runner = evaluate.Runner(work, recipe_obj)
    obs, _ = runner.env.reset(seed=first)
    z = runner.predictor.encode(obs["rgb"], obs["depth"], obs["mask"])
    key = jax.random.PRNGKey(5)
    want = pol.best_of(actor, critic, recipe_obj.eval.critic_candidates)(z, 0.2, obs["mask"], key)
    np.testing.assert_array_equal(runner.policy("ours_critic")(z, 0.2, obs["mask"], key), want)
    np.testing.assert_array_equal(
        runner.policy("ours")(z, 0.2, obs["mask"], key), pol.greedy(actor)(z, 0.2, obs["mask"])
    )
    runner.close()

    assert evaluate.main(["--workdir", str(work), "--methods", "ours,oracle", "--no-progress"]) == 2
    assert "unknown method 'oracle'" in capsys.readouterr().err
    assert evaluate.main(["--workdir", str(work), "--methods", "ours,ours_critic-seed1", "--no-progress"]) == 2
    assert "'ours_critic-seed1' names a training seed" in capsys.readouterr().err
    assert evaluate.main([*argv, "--scenes", "0"]) == 2
    assert "--scenes must be at least 1" in capsys.readouterr().err
    assert evaluate.main(["--workdir", str(tmp_path / "none")]) == 2
    assert "not a python -m jpg.train workdir" in capsys.readouterr().err


def test_ours_resample_samples_after_a_push_that_left_p_where_it_was(smoke_workdir, tmp_path):
    """ours_resample acts as ours until a push moves P by less than STILL_P; then it samples."""
    from jpg.config import from_dict
    from jpg.recipe import Recipe

    work = tmp_path / "w"
    shutil.copytree(smoke_workdir, work, ignore=shutil.ignore_patterns("data", "eval"))
    recipe = from_dict(Recipe, json.loads((work / "recipe.json").read_text()))
    runner = evaluate.Runner(work, recipe)
    seed = recipe.seeds.validation[0]
    pol, actor = policy_lib.load(work / "ckpt" / "policy" / "ours")

    # the sampled action: the policy's squashed Gaussian under the key, not its mean
    obs, _ = runner.env.reset(seed=seed)
    z = runner.predictor.encode(obs["rgb"], obs["depth"], obs["mask"])
    key = jax.random.PRNGKey(3)
    act = runner.policy("ours_resample")
    greedy = pol.greedy(actor)(z, 0.2, obs["mask"])
    np.testing.assert_array_equal(act(z, 0.2, obs["mask"], key, False), greedy)
    sampled = act(z, 0.2, obs["mask"], key, True)
    np.testing.assert_array_equal(sampled, act(z, 0.2, obs["mask"], key, True))  # the key decides it
    _, want = pol.act(actor, z, 0.2, pol.frame(obs["mask"]), key)
    np.testing.assert_allclose(sampled, np.asarray(want), atol=1e-6)
    assert np.abs(sampled - greedy).max() > 1e-3 and np.all(np.abs(sampled) <= 1)

    # which pushes sample: P scripted, the policy recorded
    calls = []
    runner._policies["ours_resample"] = lambda z, p, mask, key, sample: calls.append(sample) or np.ones(3, np.float32)
    for script, want_samples in (
        ([0.1, 0.1, 0.105, 0.3, 0.3], [False, True, True, False, True]),  # still, still, moved, still
        ([0.1, 0.2, 0.3, 0.4, 0.45], [False] * 5),  # every push moved P
    ):
        ps = iter(script + [0.5])
        runner.predictor.encode_predict = lambda rgb, depth, mask, ps=ps: (z, next(ps))
        calls.clear()
        rec = runner.episode("ours_resample", seed, tau=0.99, max_pushes=5)
        if rec[
            "out_of_workspace"
        ]:  # a push at the box's top corner touches little; if it moved the target out, the check is void
            pytest.fail("a push at the box's top corner sent the target out")
        assert rec["p"][: len(script)] == script and calls == want_samples[: rec["pushes"]]
    runner.close()
