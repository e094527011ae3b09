import json
import re
import shutil
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

from jpg import train
from jpg.config import ConfigError
from jpg.eval import methods
from tests.conftest import inline


def test_smoke_recipe_produces_every_output(smoke_workdir):
    for path in (
        "data/manifest.json",
        "ckpt/ae",
        "ckpt/gsp",
        "gsp/latents.npz",
        "figures/gsp_accuracy.png",
        "figures/ae_loss.png",
        "stages/collect.json",
        "stages/ae.json",
        "stages/gsp.json",
        "ckpt/sac/ours",
        "ckpt/sac/sac_no_gsp",
        "sac/ours/episodes.jsonl",
        "sac/sac_no_gsp/episodes.jsonl",
        "figures/sac_reward.png",
        "figures/grasp_success_training.png",
        "figures/threshold_sweep.png",
        "figures/filmstrip.png",
        "eval/results.json",
        "report.md",
        "stages/sac.json",
        "stages/eval.json",
    ):
        assert (smoke_workdir / path).exists(), path
    m = json.loads((smoke_workdir / "gsp" / "metrics.json").read_text())
    assert set(m["test"]) == {"accuracy", "f1", "auc", "ece"}
    assert m["sizes"]["test"] > 0 and len(m["history"]["val_accuracy"]) >= 1


def test_finished_stages_are_skipped(smoke_workdir, tmp_path, capsys):
    # on a copy: the run takes the workdir's lock and writes its recipe, and the shared
    # smoke workdir is read by tests running beside this one (pytest-xdist)
    work = tmp_path / "wd"
    shutil.copytree(smoke_workdir, work)
    before = (work / "stages" / "gsp.json").read_text()
    train.run(train.load_recipe("train/smoke.toml"), work, progress=False)
    out = capsys.readouterr().out
    assert out.count("finished earlier, skipped") == 5
    assert (work / "stages" / "gsp.json").read_text() == before


def test_an_unregistered_method_stops_the_command_before_any_work(tmp_path, capsys):
    """A recipe may name a plugin's method (it loads); without the plugin, the command stops
    before the first stage, naming the method and --plugin."""
    recipe = tmp_path / "r.toml"
    recipe.write_text("[eval]\nmethods = ['ours', 'oracle']\n")
    work = tmp_path / "work"
    assert train.load_recipe(recipe).eval.methods == ("ours", "oracle")
    assert train.main(["--recipe", str(recipe), "--workdir", str(work)]) == 2
    err = capsys.readouterr().err
    assert "eval.methods names 'oracle'" in err and "--plugin" in err and not work.exists()


@pytest.mark.parametrize(
    "text, words",
    [
        ("[collect]\nscene = 'envs/nowhere.toml'\n", "envs/nowhere.toml, which does not exist"),
        ("[gsp]\nlearning_rate = 'fast'\n", "gsp.learning_rate"),
        ("[ae]\nepochs = 0\n", "ae.epochs"),
        ("[sack]\nsteps = 1\n", "'sack' is not a known key"),
        ("[collect]\nval_percent = 50\ntest_percent = 50\n", "leave a training split"),
        ("[ae]\nchannels = [8, 8, 8, 8, 8, 8, 8]\n", "divisible by 128"),
        ("[sac]\nreward = 'latent'\n", "'sac.reward' must be one of gsp .ours"),
        ("[sac_no_gsp]\nreward = 'gsp'\n", "'sac_no_gsp.reward' must be 'latent'"),
        (
            "[seeds]\ntest = [1000010, 1000100]\n",
            "the blocks 'train' .* and 'test' .* overlap",
        ),
        ("[collect]\nfirst_seed = 3000000\n", "of 'collect' .* leave the train block"),
        ("[seeds]\ntest = [3000000, 3000099]\n", "of 'eval .test scenes.' .* leave the test block"),
        ("[sac.agent]\nbatch_size = 512\nbuffer_size = 100\n", "cannot exceed agent.buffer_size"),
        ("[sac]\ntau_threshold = 2.0\n", "sac.tau_threshold"),
        ("[eval]\nmax_pushes = 6\n", "'eval.max_pushes' is 6, but the scene"),
        ("[sac_no_gsp]\nreward = 'latent'\nmax_pushes = 7\n", "'sac_no_gsp.max_pushes' is 7, but the scene"),
        ("[sac]\nfirst_seed = 2500000\n", "overlap"),
        ("[sac]\nstill_reward = -1.0\n", "'sac.still_reward' was removed on 2026-12-17"),
        ("[sac_no_gsp]\nreward = 'latent'\nskip_threshold = 0.9\n", "'sac_no_gsp.skip_threshold' was removed"),
        (
            "[sac_no_gsp]\nreward = 'latent'\nreward_threshold = 0.7\n",
            "reward_threshold = 0.7 is not used by reward = 'latent'",
        ),
        ("[sac]\nreward = 'gsp_gain'\n", "'sac.reward' must be one of 'gsp', 'latent', got 'gsp_gain'"),
        ("[sac]\nlatent_delta = 0.05\n", "sac: latent_delta = 0.05 is not used by reward = 'gsp'"),
    ],
)
def test_bad_recipe_fails_before_any_work(tmp_path, capsys, text, words):
    recipe = tmp_path / "r.toml"
    recipe.write_text(text)
    work = tmp_path / "work"
    with pytest.raises(ConfigError, match=words):
        train.load_recipe(recipe)
    assert train.main(["--recipe", str(recipe), "--workdir", str(work)]) == 2
    assert re.search(words.split(",")[0], capsys.readouterr().err)
    assert not work.exists()


def test_workdir_of_another_recipe_is_refused(smoke_workdir, tmp_path):
    other = train.load_recipe("train/smoke.toml")
    work = tmp_path / "wd"  # a copy: the shared smoke workdir is read by tests beside this one
    shutil.copytree(smoke_workdir, work, ignore=shutil.ignore_patterns("data"))
    other = replace(other, gsp=replace(other.gsp, epochs=7))
    with pytest.raises(ConfigError, match=r"finished stage 'gsp' used another \[gsp\] section"):
        train.run(other, work, progress=False)


def test_sections_of_unfinished_stages_may_change(tmp_path):
    """Only collect finished: a new [sac] or [eval] is fine, a new [collect] is not."""

    recipe = train.load_recipe("train/smoke.toml")
    work = tmp_path / "w"
    (work / "stages").mkdir(parents=True)
    (work / "recipe.json").write_text(json.dumps(train.to_dict(recipe)))
    (work / "stages" / "collect.json").write_text("{}")
    changed = replace(recipe, sac=replace(recipe.sac, total_steps=99), eval=replace(recipe.eval, num_scenes=9))
    train.run(changed, work, stages=(), progress=False)
    assert json.loads((work / "recipe.json").read_text())["sac"]["total_steps"] == 99
    worse = replace(changed, collect=replace(recipe.collect, num_attempts=81))
    with pytest.raises(ConfigError, match=r"\[collect\]"):
        train.run(worse, work, stages=(), progress=False)
    more_workers = replace(changed, run=replace(recipe.run, workers=5, executor="ray"))
    train.run(more_workers, work, stages=(), progress=False)  # where the work runs changes no result
    new_test = replace(changed, seeds=replace(recipe.seeds, test=(3_500_000, 3_999_999)))
    train.run(new_test, work, stages=(), progress=False)  # collection does not use the test block
    assert json.loads((work / "recipe.json").read_text())["seeds"]["test"] == [3_500_000, 3_999_999]
    new_train = replace(new_test, seeds=replace(recipe.seeds, train=(1_000_000, 2_000_000)))
    with pytest.raises(ConfigError, match=r"finished stage 'collect' used another \[seeds.train\]"):
        train.run(new_train, work, stages=(), progress=False)


def test_bad_workers_flag(tmp_path, capsys):
    work = tmp_path / "w"
    assert train.main(["--recipe", "train/smoke.toml", "--workdir", str(work), "--workers", "-1"]) == 2
    assert "--workers must be 0" in capsys.readouterr().err
    assert not work.exists()
    assert train.main(["--recipe", "train/smoke.toml", "--workdir", str(work), "--stages", "collect,sack"]) == 2
    assert "unknown stage(s) ['sack']" in capsys.readouterr().err


def test_two_training_seeds_give_per_seed_tables(smoke_workdir, tmp_path):
    """training_seeds = [0, 7]: two SAC runs per policy on their own scenes, one table per
    seed, and the table's figures the means over the seeds."""

    from jpg.recipe import SEED_STRIDE

    smoke = inline(train.load_recipe("train/smoke.toml"))
    # no hand-built cases, other budgets or retry table: this test is about the per-seed tables
    lean = replace(smoke.eval, case_variants=0, budgets=(), retry_actions=0)
    recipe = replace(smoke, training_seeds=(0, 7), eval=lean)
    work = tmp_path / "w"
    # seed 0's finished SAC runs and cached episodes come along (a finished run resumes as
    # itself, a cached episode is the one that would run): only seed 7 trains and plays
    drop = shutil.ignore_patterns("sac.json", "eval.json", "results.json", "report.md", "recipe.json")
    shutil.copytree(smoke_workdir, work, ignore=drop)
    train.run(recipe, work, stages=("sac", "eval"), progress=False)
    first = {}
    for name in ("ours", "ours-seed7", "sac_no_gsp", "sac_no_gsp-seed7"):
        first[name] = json.loads((work / "sac" / name / "summary.json").read_text())["first_seed"]
        assert (work / "ckpt" / "policy" / name).is_dir()
    assert first["ours-seed7"] - first["ours"] == SEED_STRIDE == first["sac_no_gsp-seed7"] - first["sac_no_gsp"]
    res = json.loads((work / "eval" / "results.json").read_text())
    assert [t["training_seed"] for t in res["per_seed"]] == [0, 7] and res["training_seeds"] == [0, 7]
    a, b = (t["methods"] for t in res["per_seed"])
    assert a["heuristic"] == b["heuristic"]  # no training seed: the same episodes for both tables
    for m in res["methods"]:
        assert res["methods"][m]["tcr"] == pytest.approx((a[m]["tcr"] + b[m]["tcr"]) / 2)
        if methods.get(m).policy:  # trained per seed: the mean, its interval across the seeds
            assert res["methods"][m]["episodes"] == a[m]["episodes"] + b[m]["episodes"]
        else:  # the same episodes for each seed: that one table, with its intervals over the scenes
            assert a[m] == b[m] and res["methods"][m] == a[m]
    assert res["paired"]["heuristic"]["n"] == 2 * recipe.eval.num_scenes
    for m, q in res["paired"].items():  # over seeds and scenes; a per-seed McNemar only under its own name
        assert q["ci_scenes"][0] <= q["diff"] <= q["ci_scenes"][1] and 0 < q["p_scenes"] <= 1
        assert "mcnemar_p" not in q
        assert q["max_seed_mcnemar_p"] == max(t["paired"][m]["mcnemar_p"] for t in res["per_seed"])
    assert "training seed" in (work / "report.md").read_text()


def test_a_key_added_since_a_stage_finished_counts_as_its_default(tmp_path):
    """A workdir written before [sac] had overlap_env: its finished sac stage ran with the
    key's default (sequential updates), so that default is accepted and the other is not."""

    recipe = train.load_recipe("train/smoke.toml")
    old = replace(recipe, sac=replace(recipe.sac, overlap_env=False))
    stored = train.to_dict(old)
    del stored["sac"]["overlap_env"]  # as an older version of the code wrote it
    work = tmp_path / "w"
    (work / "stages").mkdir(parents=True)
    (work / "recipe.json").write_text(json.dumps(stored))
    (work / "stages" / "sac.json").write_text("{}")
    train.run(old, work, stages=(), progress=False)  # the same run: accepted
    with pytest.raises(ConfigError, match=r"finished stage 'sac' used another \[sac\]"):
        train.run(replace(old, sac=replace(old.sac, overlap_env=True)), work, stages=(), progress=False)


def test_the_readme_command_as_written_finishes(readme_smoke_run):
    """`python -m jpg.train --recipe train/smoke.toml` with no --workdir, from a fresh folder
    holding a copy of the recipes and scenes (the suite's smoke workdir is that run): the
    default, relative workdir runs/smoke must reach the end with the recipe's local pool
    (on 2c54bda the eval stage's workers got empty models and it hung)."""
    root, rc, out, err = readme_smoke_run
    assert rc == 0 and "[eval] done" in out
    # the log holds the stages, their progress and their results: nothing of PyBullet's C code,
    # which prints once per process (so once per worker of every stage)
    assert "pybullet build time" not in out + err and "argv[0]=" not in out + err
    work = root / "runs" / "smoke"
    results = json.loads((work / "eval" / "results.json").read_text())
    assert results["methods"]["ours"]["episodes"] > 0 and (work / "report.md").is_file()
    assert json.loads((work / "recipe.json").read_text())["run"]["executor"] == "local"


def test_an_eval_worker_that_cannot_start_stops_the_command_with_its_error(smoke_workdir, tmp_path, capsys):
    """The eval stage's workers load the models the driver sends: a GSP whose calibration in
    its metadata is bad (the driver checks the payloads' sha256s, the workers load the model)
    makes every worker's initializer raise. The command must stop in seconds with the
    worker's error and a non-zero status (on 2c54bda the pool replaced the dead workers for ever)."""
    work = tmp_path / "w"
    shutil.copytree(smoke_workdir, work, ignore=shutil.ignore_patterns("eval", "eval.json", "report.md"))
    (meta_file,) = (work / "ckpt" / "gsp").glob("*/metadata.json")
    meta = json.loads(meta_file.read_text())
    meta["user"]["calibration"] = {"method": "magic"}
    meta_file.write_text(json.dumps(meta))
    t0 = time.perf_counter()
    rc = train.main(["--recipe", "train/smoke.toml", "--workdir", str(work), "--stages", "eval", "--no-progress"])
    assert rc == 1 and time.perf_counter() - t0 < 120
    err = capsys.readouterr().err
    assert "a worker process could not start" in err and "CheckpointError" in err and "calibration" in err
    assert not (work / "stages" / "eval.json").exists()


# ------------------------------------------------------------------ one run per workdir, a recipe that cannot drift
def test_a_second_process_on_a_busy_workdir_is_refused_naming_the_holder(tmp_path, capsys):
    import subprocess
    import sys

    work = tmp_path / "w"
    work.mkdir()
    holder = subprocess.Popen(
        [sys.executable, "-c", f"from jpg.files import WorkdirLock; import time\nwith WorkdirLock({str(work)!r}):\n"
         "    print('held', flush=True); time.sleep(60)"],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        t0 = time.perf_counter()
        rc = train.main(["--recipe", "train/smoke.toml", "--workdir", str(work), "--stages", "collect"])
        assert rc == 2 and time.perf_counter() - t0 < 30
        err = capsys.readouterr().err
        assert f"pid {holder.pid}" in err and "in use by another process" in err
        assert not (work / "recipe.json").exists() and not (work / "data").exists()
        from jpg import evaluate, weights

        assert evaluate.main(["--workdir", str(work), "--tau", "0.9", "--methods", "direct"]) == 2
        assert weights.main(["export", "--workdir", str(work), "--out", str(tmp_path / "o")]) == 2
        assert capsys.readouterr().err.count(f"pid {holder.pid}") == 2
    finally:
        holder.kill()
        holder.wait()
    train.run(train.load_recipe("train/smoke.toml"), work, stages=(), progress=False)  # free again


def test_an_unfinished_stage_refuses_a_changed_recipe(tmp_path):
    """A started collect (its start record there, no report) and a recipe with fewer attempts:
    on 2c54bda it went on, kept the old shards, and data.load returned 80 attempts for 40."""

    recipe = train.load_recipe("train/smoke.toml")
    work = tmp_path / "w"
    (work / "stages").mkdir(parents=True)
    (work / "stages" / "collect.started.json").write_text(json.dumps({"recipe": train.to_dict(recipe)}))
    fewer = replace(recipe, collect=replace(recipe.collect, num_attempts=40))
    with pytest.raises(ConfigError, match=r"unfinished stage 'collect' used another \[collect\]"):
        train.run(fewer, work, stages=("collect",), progress=False)
    train.run(
        replace(recipe, eval=replace(recipe.eval, num_scenes=9)), work, stages=(), progress=False
    )  # not collect's


def test_a_finished_stage_keeps_its_recipe_through_force(smoke_workdir, tmp_path):
    """--force --stages ... rewrote recipe.json on 2c54bda, and the next run took the changed
    recipe for the record. Each stage's report holds its own recipe now."""

    work = tmp_path / "w"
    shutil.copytree(smoke_workdir, work, ignore=shutil.ignore_patterns("data"))
    recipe = train.load_recipe("train/smoke.toml")
    changed = replace(recipe, gsp=replace(recipe.gsp, epochs=9))
    train.run(changed, work, stages=(), progress=False, force=True)
    assert json.loads((work / "recipe.json").read_text())["gsp"]["epochs"] == 9
    with pytest.raises(ConfigError, match=r"finished stage 'gsp' used another \[gsp\]"):
        train.run(changed, work, stages=(), progress=False)
    train.run(recipe, work, stages=(), progress=False)  # the recipe the stages ran with


def test_no_stage_is_an_error(tmp_path, capsys):
    work = tmp_path / "w"
    assert train.main(["--recipe", "train/smoke.toml", "--workdir", str(work), "--stages", ","]) == 2
    assert "--stages names no stage" in capsys.readouterr().err and not work.exists()


def test_a_truncated_recipe_json_is_a_one_line_error(tmp_path, capsys):
    work = tmp_path / "w"
    (work / "stages").mkdir(parents=True)
    (work / "recipe.json").write_text('{"name": "smo')
    (work / "stages" / "collect.json").write_text("{}")
    assert train.main(["--recipe", "train/smoke.toml", "--workdir", str(work), "--stages", "collect"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "recipe.json" in err and "damaged" in err and "Traceback" not in err


def test_a_stage_without_the_ones_before_it_is_a_one_line_error(tmp_path, capsys):
    work = tmp_path / "w"
    assert train.main(["--recipe", "train/smoke.toml", "--workdir", str(work), "--stages", "gsp"]) == 2
    err = capsys.readouterr().err
    assert "stage 'gsp' needs the stage(s) collect, ae" in err and not work.exists()


def test_a_damaged_checkpoint_found_by_the_driver_is_a_one_line_error(smoke_workdir, tmp_path, capsys):
    work = tmp_path / "w"
    shutil.copytree(smoke_workdir, work, ignore=shutil.ignore_patterns("eval", "eval.json", "report.md"))
    (state,) = (work / "ckpt" / "gsp").glob("*/state.pkl")
    state.write_bytes(state.read_bytes()[:-1] + b"\x00")  # one byte changed: its sha256 no longer matches
    rc = train.main(["--recipe", "train/smoke.toml", "--workdir", str(work), "--stages", "eval", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("error: ") and "sha256" in err and "Traceback" not in err


PLUGIN = """
from jpg.eval.methods import Method, register


def start(ctx):  # once per episode: ctx is a jpg.eval.methods.Context
    greedy = ctx.greedy(ctx.sac_run)  # the SAC run's mean action, jitted once per worker
    return lambda obs, info, z, p: (greedy(z, p, obs["mask"], obs["depth"]), {"p": 0.0})  # an extra named like a field


register(Method("my_method", start, gated=True, policy="ours"))
"""


def test_a_plugins_method_reaches_table_one_and_an_edit_reruns_its_episodes(smoke_workdir, tmp_path):
    """The plugin of docs/evaluation.md, named in a recipe's eval.methods, reaches Table I
    through ``python -m jpg.train --recipe R --plugin FILE``. It acts as ours does, so its
    figures are ours' (its extra named ``p`` changes nothing); an edit of its source reruns
    its episodes and no other method's."""
    repo = Path(__file__).resolve().parents[1]
    work = tmp_path / "run"
    shutil.copytree(smoke_workdir, work, ignore=shutil.ignore_patterns("data", "eval.json", "results.json"))
    plugin = tmp_path / "my_plugin.py"
    plugin.write_text(PLUGIN)
    recipe = tmp_path / "with_plugin.toml"
    recipe.write_text(
        f'base = "{repo / "train" / "smoke.toml"}"\nname = "smoke"\n\n[run]\nexecutor = "inline"\n\n'
        '[eval]\nmethods = ["ours", "my_method"]\nbudgets = []\ncase_variants = 0\nretry_actions = 0\n'
        "num_scenes = 2\nvalidation_scenes = 1\nsweep_taus = [0.9]\n"
    )
    cmd = [sys.executable, "-m", "jpg.train", "--recipe", str(recipe), "--workdir", str(work)]
    cmd += ["--stages", "eval", "--no-progress", "--plugin", str(plugin)]

    def run():
        (work / "stages" / "eval.json").unlink(missing_ok=True)
        r = subprocess.run(cmd, cwd=repo, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-3000:]
        eps = [json.loads(x) for x in (work / "eval" / "episodes.jsonl").read_text().splitlines()]
        return json.loads((work / "eval" / "results.json").read_text()), eps

    res, eps = run()
    ours, mine = res["methods"]["ours"], res["methods"]["my_method"]
    assert mine["tcr"] == ours["tcr"] and mine["apc"] == ours["apc"] and mine["psr"] == ours["psr"]
    assert res["paired"]["my_method"]["diff"] == 0.0
    own = [e for e in eps if e["method"] == "my_method"]
    assert own and all(len(e["p"]) == e["pushes"] + 1 and e["extras"]["p"] == [0.0] * e["pushes"] for e in own)
    assert len({e["settings"]["plugin_sha256"] for e in own}) == 1
    n_ours = sum(e["method"] == "ours" for e in eps)
    plugin.write_text(PLUGIN + "# edited\n")
    _, again = run()
    assert sum(e["method"] == "my_method" for e in again) == 2 * len(own)  # every episode of it ran again
    assert sum(e["method"] == "ours" for e in again) == n_ours  # ours' came from the cache
    bad = subprocess.run([*cmd[:-1], str(tmp_path / "none.py")], cwd=repo, capture_output=True, text=True)
    assert bad.returncode == 2 and "plugin" in bad.stderr and "does not exist" in bad.stderr
