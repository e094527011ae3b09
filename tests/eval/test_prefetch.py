"""jpg.eval.prefetch: the eval's policy-free validation sweeps on the workers the sac stage leaves idle."""

import json
import shutil
import time
from pathlib import Path

from jpg.eval import episodes, prefetch
from jpg.executor import Executor, RunConfig
from jpg.recipe import load_recipe


def _until_cached(args) -> str:
    """A stand-in for a long SAC run: returns once ``n`` records are in the eval cache ``path``."""
    path, n = args
    end = time.monotonic() + 120
    while time.monotonic() < end:
        if Path(path).is_file() and len(Path(path).read_text().splitlines()) >= n:
            return "trained"
        time.sleep(0.1)
    raise TimeoutError(f"no {n} records in {path}")


def test_an_idle_worker_runs_the_policy_free_sweeps_into_the_cache_as_the_eval_would(smoke_workdir, tmp_path):
    recipe = load_recipe("train/smoke.toml")
    work = tmp_path / "run"
    shutil.copytree(smoke_workdir, work, ignore=shutil.ignore_patterns("eval"))
    free = prefetch.jobs(recipe)
    # the gated methods without a policy, on the validation scenes only: never a test scene
    assert {j.run.method for j in free} == {"heuristic_gsp", "random_gsp"}
    assert {j.seed for j in free} == set(recipe.validation_seeds())
    cache = work / "eval" / "episodes.jsonl"
    with Executor(RunConfig(executor="local", workers=2)) as ex:
        out, made = prefetch.beside(ex, _until_cached, [(str(cache), 3)], work, recipe)
    assert out == ["trained"]  # the items' own results, in order
    lines = cache.read_text().splitlines()
    assert made == len(lines) >= 3
    # each record is the one the eval stage makes: the smoke run's own, field for field
    own = {}
    for line in (smoke_workdir / "eval" / "episodes.jsonl").read_text().splitlines():
        r = json.loads(line)
        own[(r["method"], r["seed"], r["tau"], r["max_pushes"], r.get("case"))] = r
    for line in lines:
        r = json.loads(line)
        assert r["method"] in ("heuristic_gsp", "random_gsp") and r.get("case") is None
        assert r == own[(r["method"], r["seed"], r["tau"], r["max_pushes"], None)]
    # and the eval stage takes them from the cache: none of them is left to run
    left = set(episodes.plan(work, recipe, free).todo)
    made_jobs = {
        episodes.Job(episodes.Run(r["method"], r["method"]), r["seed"], r["tau"], r["max_pushes"])
        for r in map(json.loads, lines)
    }
    assert made_jobs <= set(free) and not made_jobs & left


def test_without_policy_free_sweeps_or_off_a_local_executor_it_is_a_plain_map(smoke_workdir, tmp_path):
    from dataclasses import replace

    recipe = load_recipe("train/smoke.toml")
    lean = replace(recipe, eval=replace(recipe.eval, methods=("ours", "heuristic", "direct")))
    assert prefetch.jobs(lean) == []
    with Executor(RunConfig(executor="inline")) as ex:
        assert prefetch.beside(ex, abs, [-1, -2], smoke_workdir, recipe) == ([1, 2], 0)
