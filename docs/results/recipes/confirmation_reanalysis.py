"""The confirmation's cached episodes read again under the yardstick's fixed tau rule: no
episode is run.

Usage (from the repository root):

    python docs/results/recipes/confirmation_reanalysis.py OUT.json

Copies ``docs/results/confirmation/workdir`` into a temporary folder, and there reads its
validation sweeps (every gated method, 300 scenes) and its test episodes (1,000 scenes)
through the evaluation's own functions, with an executor that refuses to run anything: a
figure that would need a new episode (a method at a tau its test scenes never ran at) is
reported as not run. Writes, for each gated method, its tau by every rule, Table I's row
at the fixed rule's tau where the test episodes exist, ours against it there, the
matched-APC gap on the validation frontiers, and PSR by the P a push starts from on the
test scenes.
"""

from __future__ import annotations

import gzip
import shutil
import sys
import tempfile
from pathlib import Path

from jpg import files as files_lib
from jpg.config import read_json
from jpg.eval import ledger, protocol
from jpg.eval import methods as methods_lib
from jpg.eval.episodes import runs_of
from jpg.eval.methods import REFERENCE
from jpg.eval.stats import psr_by_p
from jpg.recipe import TAU_RULES, from_stored

BUNDLE = Path(__file__).resolve().parent.parent / "confirmation" / "workdir"
FIXED = "max_tcr_1se_scenes"


class NoRun:
    """An executor that runs nothing: every figure must come from the cached episodes."""

    def map(self, fn, todo, init=None, init_args=()):
        todo = list(todo)
        if todo:
            raise LookupError(f"{len(todo)} episodes are not in the cache (first: {todo[0]})")
        return iter(())

    def close(self):
        pass


def table_at(wd: Path, recipe, methods: list[str], taus: dict) -> dict | None:
    """Table I's rows and ours against the others at ``taus``, or None if an episode is missing."""
    try:
        per_seed, eps = protocol._seed_tables(wd, recipe, methods, recipe.test_seeds(), taus, REFERENCE, False, NoRun())
    except LookupError:
        return None
    table, paired = protocol._aggregate(per_seed, eps, methods)
    keep = ("tcr", "gsr", "apc", "psr", "ci")
    return {
        "taus": taus,
        "methods": {m: {k: table[m][k] for k in keep} for m in methods},
        "paired": paired,
        "psr_by_p": {m: psr_by_p([e for per in protocol._distinct(m, eps[m]) for e in per]) for m in methods},
    }


def main(out: Path) -> None:
    with tempfile.TemporaryDirectory(prefix="jpg-reanalysis-") as tmp:
        wd = Path(tmp) / "confirm"
        shutil.copytree(BUNDLE, wd, ignore=shutil.ignore_patterns("episodes.jsonl.gz"))
        with gzip.open(BUNDLE / "eval" / "episodes.jsonl.gz", "rb") as src:
            (wd / "eval" / "episodes.jsonl").write_bytes(src.read())
        recipe = from_stored(read_json(wd / "recipe.json", "the confirmation's recipe"), source="recipe.json")
        gated = [m for m in recipe.eval.methods if methods_lib.get(m).gated]
        swept = protocol._sweeps(wd, recipe, gated, False, NoRun())
        choices = {
            m: {r: protocol.choose_tau(sw, r, recipe.eval.tau_threshold) for r in TAU_RULES if r != "fixed"}
            for m, (sw, _) in swept.items()
        }
        tau = choices[REFERENCE][FIXED]
        bundle = read_json(BUNDLE / "eval" / "results.json", "the confirmation's results")
        test = recipe.test_seeds()
        name = f"train/{recipe.name}.toml"
        with ledger.test_look(wd, bundle["models"], name, [test[0], test[-1]]) as look:
            result = reanalysis(wd, recipe, gated, swept, choices, tau)
            # NoRun read only cached episodes: those of the confirmation's table (its digest)
            look["results"] = {
                **result,
                "models": bundle["models"],
                "commit": protocol.commit(),
                "seeds": test,
                "tau": {"rule": FIXED, "value": tau},
                "episodes_digest": bundle["episodes_digest"],
            }
        print(f"test ledger: {look['recorded']}")
    files_lib.write_json(out, result)
    print(f"wrote {out}")
    for m in gated:
        print(f"{m:18s} " + "  ".join(f"{r} {choices[m][r]:g}" for r in choices[m]))


def reanalysis(wd: Path, recipe, gated: list[str], swept: dict, choices: dict, tau: float) -> dict:
    """The figures the script writes (every test episode read from the cache)."""
    result = {
        "what": "the confirmation's cached episodes read again under max_tcr_1se_scenes; no episode run",
        "scenes": [recipe.test_seeds()[0], recipe.test_seeds()[-1]],
        "validation_scenes": len(recipe.validation_seeds()),
        "tau_choices": choices,
        "frontier": {m: [{k: q[k] for k in ("tau", "tcr", "apc")} for q in sw] for m, (sw, _) in swept.items()},
        "frontier_gap": {  # ours at the fixed rule's tau, and at the tau the confirmation used
            f"at_{t:g}": protocol.frontier_gaps(recipe, {m: recs for m, (_, recs) in swept.items()}, t)
            for t in (tau, choices[REFERENCE]["max_tcr_1se"])
        },
        "as_run": table_at(wd, recipe, gated, {m: choices[m]["max_tcr_1se"] for m in gated}),
        "fixed_rule": {m: None for m in gated},
        "policies": {m: [r.name for r in runs_of(recipe, m)] for m in gated},
    }
    fixed = {m: choices[m][FIXED] for m in gated}
    result["fixed_rule"] = table_at(wd, recipe, gated, fixed) or {
        "taus": fixed,
        "missing": "some method's test episodes at its fixed-rule tau were never run",
    }
    for m in gated:  # each alone, where the whole table cannot be made
        if "missing" in result["fixed_rule"]:
            result["fixed_rule"][m] = table_at(wd, recipe, [REFERENCE, m], {REFERENCE: tau, m: fixed[m]})
    return result


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(Path(sys.argv[1]))
