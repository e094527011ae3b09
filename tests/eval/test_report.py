"""jpg.eval.report: the sentences and tables of report.md."""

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
