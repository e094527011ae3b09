"""jpg.eval.episodes: typed runs and jobs, the episode loop, and the episode cache."""

import json
import shutil
from dataclasses import replace

import pytest

from jpg.eval import episodes
from jpg.eval.episodes import Job, Run, runs_of
from jpg.recipe import Recipe, load_recipe
from tests.conftest import inline


def _jobs(recipe, records):
    """The jobs of cached records (their runs looked up among the recipe's)."""
    runs = {r.name: r for m in recipe.eval.methods for r in runs_of(recipe, m)}
    return [
        Job(runs[e["method"]], e["seed"], e["tau"], e["max_pushes"], e.get("case"), e.get("retry_actions"))
        for e in records
    ]


class Recording:
    """An executor that runs nothing and records what it was given."""

    def __init__(self, make=None):
        self.jobs = []
        self.make = make or (lambda job, recipe: {"method": job.run.name, "seed": job.seed})

    def map(self, fn, todo, init, init_args):
        self.jobs += list(todo)
        for job in todo:
            yield self.make(job, init_args[1])


def test_runs_are_typed_records_one_per_training_seed():
    recipe = replace(Recipe(), training_seeds=(0, 7))
    assert runs_of(recipe, "ours") == [Run("ours", "ours", "ours"), Run("ours", "ours-seed7", "ours-seed7")]
    assert runs_of(recipe, "sac_no_gsp")[1] == Run("sac_no_gsp", "sac_no_gsp-seed7", "sac_no_gsp-seed7")
    assert runs_of(recipe, "heuristic") == [Run("heuristic", "heuristic")] * 2  # no policy: one run for all
    assert Job(Run("ours", "ours", "ours"), 5, 0.8, 3).index() == ("ours", 5, "0.8000", 3)
    from jpg.eval import cases  # a hand-built case's variant: the case and its layout's hash too

    case = Job(Run("ours", "ours", "ours"), 5, 0.8, 3, "covered").index()
    assert (
        case
        == ("ours", 5, "0.8000", 3, "covered", cases.digest("covered", 5))
        != Job(Run("ours", "ours", "ours"), 5, 0.8, 3).index()
    )
    # the retry protocol's episodes are cached apart from the one-grasp ones of the same scene
    assert Job(Run("ours", "ours", "ours"), 5, 0.8, 3, None, 10).index() == ("ours", 5, "0.8000", 3, "retry", 10)


def test_the_retry_protocol_grasps_again_after_a_miss_within_its_budget(smoke_workdir):
    """A direct grasp on a walled target misses every time: with retries it grasps until the
    budget is spent; a pushing method spends its last action on a grasp and never more than
    the budget; a target lifted ends the episode."""
    recipe = load_recipe("train/smoke.toml")
    worker = episodes.Worker(smoke_workdir, recipe)
    try:
        direct = worker.episode(runs_of(recipe, "direct")[0], 0, 0.5, 0, case="boxed_in", actions=3)
        assert direct["kinds"] == ["grasp"] * 3 and direct["grasps"] == [False] * 3 and not direct["grasp_success"]
        assert direct["actions"] == 3 and len(direct["p"]) == 4  # P at the start and after each missed grasp
        lone = worker.episode(runs_of(recipe, "direct")[0], 0, 0.5, 0, case="lone", actions=3)
        assert lone["kinds"] == ["grasp"] and lone["grasp_success"]
        heur = worker.episode(runs_of(recipe, "heuristic")[0], 1, 0.5, 2, case="sandwiched", actions=4)
        assert heur["actions"] <= 4 and heur["kinds"][-1] == "grasp" or heur["out_of_workspace"]
        assert heur["kinds"][:2] == ["push", "push"] and heur["pushes"] == heur["kinds"].count("push")
        one = worker.episode(runs_of(recipe, "heuristic")[0], 1, 0.5, 2, case="sandwiched")
        assert "kinds" not in one and one["pushes"] == 2  # the one-grasp record is as it was
    finally:
        worker.close()


def test_interrupted_eval_resumes_with_the_same_episodes(smoke_workdir, tmp_path, open_look):
    """Half the cached episodes and a line cut mid-write: the rest run again and equal the originals."""
    recipe = inline(load_recipe("train/smoke.toml"))
    work = tmp_path / "w"
    shutil.copytree(smoke_workdir, work, ignore=shutil.ignore_patterns("data"))
    cache = work / "eval" / "episodes.jsonl"
    test = set(recipe.test_seeds())  # the test scenes' episodes: every method, a few scenes each
    lines = [
        x
        for x in cache.read_text().splitlines()
        if (r := json.loads(x))["seed"] in test and "case" not in r and "retry_actions" not in r
    ]
    keep = lines[: len(lines) // 2]
    cache.write_text("\n".join(keep) + "\n" + lines[len(keep)][:25])
    original = [json.loads(x) for x in lines]
    with open_look(work):
        got = episodes.run_jobs(work, recipe, _jobs(recipe, original), progress=False)
    assert list(got.values()) == original  # deterministic: the re-run episodes are the same
    assert len([x for x in cache.read_text().splitlines() if x.startswith("{") and x.endswith("}")]) >= len(lines)


def test_cached_episodes_carry_their_methods_settings(smoke_workdir, tmp_path, open_look):
    """An episode is reused only under the settings it ran with (the heuristic's depth below
    the top). Another value, or a record written before the setting was recorded, runs
    again; the other methods' episodes stay."""
    recipe = load_recipe("train/smoke.toml")
    work = tmp_path / "w"
    shutil.copytree(smoke_workdir, work, ignore=shutil.ignore_patterns("data"))
    cache = work / "eval" / "episodes.jsonl"
    cached = [json.loads(x) for x in cache.read_text().splitlines()]
    heur = [e for e in cached if e["method"] in ("heuristic", "heuristic_gsp")]
    assert {e["method"] for e in heur} == {"heuristic", "heuristic_gsp"} and all(
        e["settings"]["heuristic_below_top_m"] == recipe.eval.heuristic_below_top_m for e in heur
    )
    jobs = _jobs(recipe, cached)

    def make(job, rcp):
        return {
            "method": job.run.name,
            "seed": job.seed,
            "tau": job.tau,
            "max_pushes": job.max_pushes,
            "new": True,
            **{"pushes": 0, "p": [0.5], "points": [], "grasped": True, "grasp_success": True},
            "out_of_workspace": False,
            "settings": episodes.settings_of(job.run.method, rcp),
        }

    with open_look(work):
        ex = Recording(make)
        assert episodes.run_jobs(work, recipe, jobs, progress=False, executor=ex) == dict(zip(jobs, cached))
        assert ex.jobs == []  # the same settings: everything from the cache

        deeper = replace(recipe, eval=replace(recipe.eval, heuristic_below_top_m=0.02))
        got = episodes.run_jobs(work, deeper, jobs, progress=False, executor=ex)
        assert sorted(j.index() for j in ex.jobs) == sorted(j.index() for j in _jobs(recipe, heur))
        assert all(bool(got[j].get("new")) == j.run.method.startswith("heuristic") for j in jobs)
        ex.jobs.clear()  # both values are in the cache now
        episodes.run_jobs(work, recipe, jobs, progress=False, executor=ex)
        episodes.run_jobs(work, deeper, jobs, progress=False, executor=ex)
        assert ex.jobs == []

        # a record from before the setting was recorded is not taken for one with it
        first = dict(heur[0], settings={})
        cache.write_text("".join(json.dumps(first if e == heur[0] else e) + "\n" for e in cached))
        job = _jobs(recipe, [first])[0]
        episodes.run_jobs(work, recipe, [job], progress=False, executor=ex)
        assert ex.jobs == [job]


def test_cached_episodes_are_reused_only_with_the_models_and_scene_they_ran_with(smoke_workdir, tmp_path, open_look):
    """After retraining in place (here: a GSP checkpoint saved again with other parameters),
    every cached episode runs again; on 2c54bda the old episodes were reused."""
    from jpg import ckpt

    recipe = load_recipe("train/smoke.toml")
    work = tmp_path / "w"
    shutil.copytree(smoke_workdir, work, ignore=shutil.ignore_patterns("data"))
    cached = [json.loads(x) for x in (work / "eval" / "episodes.jsonl").read_text().splitlines()]
    jobs = _jobs(recipe, cached)
    prov = episodes.provenance(work, recipe, {j.run for j in jobs})
    assert all(e["provenance"] == prov[e["method"]] for e in cached)
    assert prov["ours"]["policy"] and prov["direct"]["policy"] is None and len(prov["ours"]["gsp"]) == 64

    with open_look(work):
        nothing = Recording()
        episodes.run_jobs(work, recipe, jobs, progress=False, executor=nothing)
        assert nothing.jobs == []  # the same models: every episode comes from the cache
        state = ckpt.restore(work / "ckpt" / "gsp")
        meta = ckpt.metadata(work / "ckpt" / "gsp")
        state["params"] = {k: {n: a + 1 for n, a in v.items()} for k, v in state["params"].items()}
        ckpt.save(work / "ckpt" / "gsp", meta["step"], state, meta["user"], keep=1)  # retrained in place
        again = Recording()
        episodes.run_jobs(work, recipe, jobs, progress=False, executor=again)
        assert sorted(j.index() for j in again.jobs) == sorted({j.index() for j in jobs})


def test_an_episode_that_the_env_refuses_is_a_bug_not_a_result(smoke_workdir):
    recipe = load_recipe("train/smoke.toml")
    worker = episodes.Worker(smoke_workdir, recipe)
    try:
        worker.env.cfg = replace(worker.env.cfg, max_pushes=1)  # the env now refuses a second push
        with pytest.raises(RuntimeError, match="the env refused push 2 of heuristic"):
            worker.episode(runs_of(recipe, "heuristic")[0], recipe.seeds.validation[0], 0.5, 2)
    finally:
        worker.close()
