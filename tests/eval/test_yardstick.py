"""jpg.eval.yardstick: the report's yardstick sections and the matched-effort figure."""

import json

from jpg.eval import yardstick


def test_the_sections_render_the_smoke_runs_results(smoke_workdir, tmp_path):
    res = json.loads((smoke_workdir / "eval" / "results.json").read_text())
    text = "\n".join(yardstick.lines(res))
    for words in (
        "| method | max_tcr | max_tcr_1se | max_tcr_1se_scenes |",
        "at its own max-TCR tau",
        "At matched effort",
        "PSR as the paper defines it",
        f"The retry protocol (Xu et al. 2021, VFT): after a missed grasp the episode goes on until the target is "
        f"lifted or {res['retry']['actions']} actions",
        "paired by variant",
    ):
        assert words in text, words
    # every case the smoke run played: the retry table and the paired tests (the report has the third)
    assert all(text.count(f"| {c} |") == 2 for c in res["cases"]) and len(res["cases"]) >= 2
    yardstick.plot_frontier_gap(res, tmp_path / "gap.png")
    assert (tmp_path / "gap.png").stat().st_size > 10_000


def test_undefined_figures_are_written_as_such_and_empty_sections_left_out():
    res = {
        "frontier": {
            "ours": [{"tau": 0.5, "tcr": 0.9, "apc": 3.0}],
            "heuristic_gsp": [{"tau": 0.5, "tcr": 0.8, "apc": 1.0}],
        },
        "frontier_gap": {
            "heuristic_gsp": {
                "diff": None,
                "ci": [None, None],
                "apc": 3.0,
                "tcr": 0.9,
                "other_tcr": None,
                "defined": 0.0,
            }
        },
        "retry": {},
        "cases": {},
    }
    text = "\n".join(yardstick.lines(res))
    assert "| heuristic_gsp | n/a | n/a | 0% |" in text  # ours' APC beyond the other's frontier: no gap
    assert "retry protocol" not in text and "tau each rule" not in text
