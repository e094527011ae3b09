"""jpg.recipe: seed blocks and the checks that span sections."""

import json

import pytest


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
