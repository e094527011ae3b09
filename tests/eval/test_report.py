"""jpg.eval.report: the sentences and tables of report.md."""

from pathlib import Path

import jpg.weights
from jpg.eval import report


def test_report_names_the_budgets_of_the_methods_it_has():
    r = {"max_pushes": 5, "gated_max_pushes": 8}
    both = {**r, "methods": dict.fromkeys(["ours", "heuristic_gsp", "heuristic", "sac_no_gsp", "direct"])}
    want = "ours, heuristic_gsp push at most 8 times; heuristic and sac_no_gsp 5 times. "
    assert report._budget_sentence(both) == want
    gated = {**r, "methods": dict.fromkeys(["ours", "random_gsp", "direct"])}
    assert report._budget_sentence(gated) == "ours, random_gsp push at most 8 times. "
    old = {"max_pushes": 5, "methods": dict.fromkeys(["ours", "heuristic"])}  # before gated_max_pushes
    assert report._budget_sentence(old) == "ours pushes at most 5 times; heuristic 5 times. "
    assert report._budget_sentence({**r, "methods": {"direct": None}}) == ""


def test_sweep_text_names_what_each_rule_picks():
    flat = [
        {"tau": 0.7, "tcr": 0.854, "apc": 1.47, "episodes": 900},
        {"tau": 0.8, "tcr": 0.861, "apc": 1.83, "episodes": 900},
        {"tau": 0.9, "tcr": 0.859, "apc": 2.37, "episodes": 900},
        {"tau": 0.6, "tcr": 0.821, "apc": 1.25, "episodes": 900},
    ]
    text = report.sweep_text([dict(q, gsr=q["tcr"], per_seed_tcr=[q["tcr"]]) for q in flat], "max_tcr", 0.5)
    assert "tau_rule max_tcr picks tau = 0.8" in text and "max_tcr_1se would pick 0.7" in text
    # a sweep without episode counts (older code) still names max_tcr's pick under another rule
    bare = [
        {"tau": q["tau"], "tcr": q["tcr"], "apc": q["apc"], "gsr": q["tcr"], "per_seed_tcr": [q["tcr"]]} for q in flat
    ]
    text = report.sweep_text(bare, "fixed", 0.5)
    assert "picks tau = 0.5" in text and "max_tcr would pick 0.8" in text and "max_tcr_1se" not in text


def test_an_older_several_seed_table_names_its_statistics_for_what_they_are():
    """Results written before p_scenes existed: with three training seeds, 'mcnemar_p' was the
    largest of the seeds' p-values beside counts summed over the seeds (the card's 108 / 74
    is not one test's counts: McNemar on them gives 0.014, not 0.532)."""
    old = {
        "training_seeds": [0, 1, 2],
        "paired": {
            "heuristic_gsp": {
                "diff": 0.038,
                "ci": [-0.001, 0.077],
                "ours_only": 108,
                "other_only": 74,
                "mcnemar_p": 0.532,
                "n": 900,
            }
        },
    }
    text = report.paired_table(old)
    assert "largest per-seed McNemar p" in text and "summed over seeds" in text and "scenes fixed" in text
    assert "| heuristic_gsp | +3.8 [-0.1, +7.7] points | 108 / 74 | 0.532 |" in text
    one = {"training_seeds": [0], "paired": {"direct": {**old["paired"]["heuristic_gsp"]}}}
    assert "| McNemar p (exact) |" in report.paired_table(one)
    # the shipped card (the confirmation's table) has the intervals and p-values over seeds and scenes
    card = (Path(jpg.weights.__file__).parent / "CARD.md").read_text()
    assert "| ours vs | TCR difference [95%, scenes and seeds] | p (scenes) |" in card


def test_a_strict_results_files_null_figures_read_as_not_available():
    """results.json writes an undefined figure as null (direct has no PSR); the tables that read
    it back (the weights card, python -m jpg.train's summary) print n/a, as for NaN in memory."""
    nan = float("nan")
    for psr, ci in ((None, [None, None]), (nan, (nan, nan))):
        m = {"gsr": 0.5, "tcr": 0.5, "apc": 0.0, "psr": psr, "ci": {"gsr": [0.4, 0.6], "psr": ci}}
        assert report._fmt_rate(m, "psr") == "n/a"
        assert report._fmt_rate(m, "gsr") == "50% [40, 60]"
