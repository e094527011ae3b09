"""jpg.recipe: seed blocks and the checks that span sections."""

import json
import re
from dataclasses import replace

import pytest

from jpg import train
from jpg.config import ConfigError
from jpg.recipe import RECIPES_DIR


def test_eval_checks_every_sac_runs_real_seed_range(tmp_path):
    """At evaluation the seeds each SAC run really used must lie in the training block, clear
    of the others, and a run without its record is an error, not a pass."""
    from dataclasses import replace

    from jpg.config import ConfigError
    from jpg.recipe import check_seeds, load_recipe

    r = load_recipe("train/smoke.toml")
    with pytest.raises(ConfigError, match="summary.json is missing"):
        check_seeds(r, tmp_path, require_sac=True)
    for name, span in (("ours", (2_000_000, 2_000_040)), ("sac_no_gsp", (2_500_000, 2_500_030))):
        (tmp_path / "sac" / name).mkdir(parents=True)
        (tmp_path / "sac" / name / "summary.json").write_text(json.dumps({"first_seed": span[0], "next_seed": span[1]}))
    check_seeds(r, tmp_path, require_sac=True)
    # ours ran past its block into the test scenes' seeds
    (tmp_path / "sac" / "ours" / "summary.json").write_text(
        json.dumps({"first_seed": 2_000_000, "next_seed": 3_000_001})
    )
    with pytest.raises(ConfigError, match="'sac \\(ours\\)' \\[2000000, 3000001\\) leave the train block"):
        check_seeds(r, tmp_path, require_sac=True)
    # ours ran into sac_no_gsp's scenes
    (tmp_path / "sac" / "ours" / "summary.json").write_text(
        json.dumps({"first_seed": 2_499_990, "next_seed": 2_500_005})
    )
    with pytest.raises(ConfigError, match="overlap the sac \\(ours\\) stage's seeds"):
        check_seeds(r, tmp_path, require_sac=True)
    check_seeds(replace(r, sac=replace(r.sac, first_seed=2_600_000)))  # before any run: first seeds only


def test_a_stored_recipe_with_removed_options_left_off_still_loads():
    """recipe.json of a run made before the experiments left jpg/ (2026-12-17) names their
    options: left off, they are dropped; used, the run is refused, naming the option."""
    from jpg.config import ConfigError, to_dict
    from jpg.recipe import Recipe, from_stored

    raw = to_dict(Recipe())
    raw["eval"] |= {"critic_candidates": 64, "contact_candidates": 8}
    raw["sac"] |= {"heuristic_share": 0.0, "still_reward": None, "skip_threshold": None}
    assert from_stored(json.loads(json.dumps(raw))) == Recipe()
    raw["sac_no_gsp"] |= {"still_reward": -1.0}
    with pytest.raises(ConfigError, match=r"used 'sac_no_gsp.still_reward' = -1.0, an option removed on 2026-12-17"):
        from_stored(raw, source="recipe.json")


RECIPES = sorted(RECIPES_DIR.glob("*.toml"))


@pytest.mark.parametrize("path", RECIPES, ids=[p.stem for p in RECIPES])
def test_every_committed_recipe_loads_and_passes_its_checks(path):
    """Each train/*.toml parses into the dataclasses and passes every cross-section rule
    (disjoint seed blocks among them: jpg.recipe.check, tested on bad recipes elsewhere),
    and its name is its file's."""
    recipe = train.load_recipe(path)
    assert recipe.name == path.stem


def test_the_recipes_are_found():
    assert {"smoke", "default", "paper", "paper_1se"} <= {p.stem for p in RECIPES}


def test_a_variant_recipe_is_its_base_with_its_own_keys(tmp_path):
    """train/seeds3.toml names train/default.toml as its base and keys of its own; the
    rest, at every depth, is the default's (jpg.config.read_toml). So for a variant of a variant."""
    default = train.load_recipe(RECIPES_DIR / "default.toml")
    seeds3 = train.load_recipe(RECIPES_DIR / "seeds3.toml")
    assert seeds3 == replace(
        default,
        name="seeds3",
        training_seeds=(0, 1, 2),
        seeds=replace(default.seeds, test=(3000100, 3999999)),
        sac=replace(default.sac, heights=0, position=False, out_reward=-1.0),
        eval=replace(default.eval, validation_scenes=200),
    )
    (tmp_path / "once.toml").write_text(f'base = "{RECIPES_DIR / "seeds3.toml"}"\n[sac]\nckpt_every = 3\n')
    (tmp_path / "twice.toml").write_text('base = "once.toml"\nname = "twice"\n[sac]\nreward_threshold = 0.7\n')
    twice = train.load_recipe(tmp_path / "twice.toml")  # once's, itself seeds3's
    assert (twice.name, twice.sac.ckpt_every, twice.sac.reward_threshold) == ("twice", 3, 0.7)
    assert replace(twice, name="seeds3", sac=seeds3.sac) == seeds3


@pytest.mark.parametrize("name", ["../../elsewhere", "a/b", "/abs", "..", "", ".hidden", "a b"])
def test_a_recipe_name_must_be_plain(tmp_path, name):
    text = (RECIPES_DIR / "smoke.toml").read_text().replace('name = "smoke"', f"name = {json.dumps(name)}")
    text = text.replace('"envs/clutter11.toml"', json.dumps(str(RECIPES_DIR.parent / "envs" / "clutter11.toml")))
    (tmp_path / "r.toml").write_text(text)
    with pytest.raises(ConfigError, match="'name' is"):
        train.load_recipe(tmp_path / "r.toml")


EXPERIMENTS = sorted((RECIPES_DIR.parent / "docs" / "results" / "recipes").glob("*.toml"))
# The results log's recipes that use an option removed on 2026-12-17 (their code is in cd9d882),
# and the option their error must name.
USES_A_REMOVED_OPTION = {
    "seeds3_gain": "'sac.reward' must be one of 'gsp'",
    "seeds3_heur": "'sac.heuristic_share' was removed",
    "seeds3_skip09": "'sac.skip_threshold' was removed",
    "seeds3_still": "'sac.skip_threshold' was removed",  # its base is seeds3_skip09
}


@pytest.mark.parametrize("path", EXPERIMENTS, ids=[p.stem for p in EXPERIMENTS])
def test_every_results_recipe_loads_or_names_the_removed_option_it_uses(path):
    """docs/results/recipes/ holds the experiments' recipes: each one still resolves to its
    settings, or fails with a ConfigError that names the removed option (never another error)."""
    if path.stem in USES_A_REMOVED_OPTION:
        with pytest.raises(ConfigError, match=USES_A_REMOVED_OPTION[path.stem]):
            train.load_recipe(path)
    else:
        assert train.load_recipe(path).name == path.stem


def test_the_results_recipes_are_found():
    assert {"confirm_20k", "gsp16k", "seeds3_heur"} <= {p.stem for p in EXPERIMENTS}


def test_reading_every_recipe_imports_no_implementation():
    """The config layer: import jpg.recipe and loading every recipe of train/ and of the
    results log import neither JAX, Flax, optax nor PyBullet (a subprocess: this one has them)."""
    import subprocess
    import sys

    script = (
        "import sys\nfrom jpg.recipe import RECIPES_DIR, load_recipe\n"
        "from pathlib import Path\n"
        "for p in sorted(RECIPES_DIR.glob('*.toml')): load_recipe(p)\n"
        "heavy = [m for m in ('jax', 'flax', 'optax', 'pybullet', 'jpg.sim.env') if m in sys.modules]\n"
        "print(heavy)\n"
    )
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "[]", (r.stdout, r.stderr[-2000:])


@pytest.mark.parametrize(
    "cases, error",
    [
        ('["lone", "boxed"]', "'cases' names 'boxed': expected some of lone, sandwiched"),
        ('["grid", "grid"]', "'cases' lists a case twice"),
    ],
)
def test_the_cases_a_recipe_plays_are_named_cases_each_once(tmp_path, cases, error):
    text = (RECIPES_DIR / "smoke.toml").read_text()
    text = text.replace('cases = ["lone", "sandwiched", "grid"]', f"cases = {cases}")
    text = text.replace('"envs/clutter11.toml"', json.dumps(str(RECIPES_DIR.parent / "envs" / "clutter11.toml")))
    (tmp_path / "r.toml").write_text(text)
    with pytest.raises(ConfigError, match=re.escape(error)):
        train.load_recipe(tmp_path / "r.toml")
    from jpg.eval import cases as cases_lib

    assert train.load_recipe(RECIPES_DIR / "default.toml").eval.cases == cases_lib.CASES  # default: all nine
