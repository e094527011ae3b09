"""``python -m jpg.evaluate``: compare methods of a trained run on its validation scenes
(where choices are made; Table I's test scenes are never used here), or sweep tau."""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from dataclasses import replace
from pathlib import Path

from jpg import files as files_lib
from jpg import stop
from jpg.config import ConfigError, from_dict, read_json, to_dict
from jpg.eval import methods as methods_lib
from jpg.eval.methods import REFERENCE
from jpg.eval.protocol import choose_tau, compare, compare_runs, validation_sweep
from jpg.eval.report import compare_runs_text, compare_text, curve_label, plot_frontier, sweep_text
from jpg.recipe import Recipe, check_seeds, from_stored
from jpg.workdir import Workdir


def _workdir_recipe(wd: Workdir, args, gated_max_pushes: int | None = None) -> Recipe:
    """A workdir's recipe with the command line's overrides (workers, --sweep's
    scenes, and ``gated_max_pushes`` where given)."""
    if not wd.recipe.is_file():
        raise FileNotFoundError(f"{wd.recipe} is missing: not a python -m jpg.train workdir")
    recipe = from_stored(read_json(wd.recipe, "the run's recipe"), source=str(wd.recipe))
    if args.workers is not None:
        recipe = replace(recipe, run=replace(recipe.run, workers=args.workers))
    if args.sweep and args.scenes is not None:
        if args.scenes < 1:
            raise ValueError(f"--scenes must be at least 1, got {args.scenes}")
        recipe = replace(recipe, eval=replace(recipe.eval, validation_scenes=args.scenes))
    if gated_max_pushes is not None:
        if not 0 <= gated_max_pushes <= 50:
            raise ValueError(f"--gated-max-pushes must be in [0, 50], got {gated_max_pushes}")
        recipe = replace(recipe, eval=replace(recipe.eval, gated_max_pushes=gated_max_pushes))
    # the overrides pass the recipe's own bounds
    return from_dict(Recipe, to_dict(recipe), source=f"{wd.recipe} with the command line's options")


def main(argv: list[str] | None = None) -> int:
    """``python -m jpg.evaluate``: compare methods on a finished run's validation scenes."""
    parser = argparse.ArgumentParser(
        prog="python -m jpg.evaluate",
        description="Compare methods of a trained run on its validation scenes (where choices are made; "
        "Table I's test scenes are never used here). Episodes are cached in the run's eval/episodes.jsonl.",
    )
    parser.add_argument("--workdir", required=True, help="a python -m jpg.train workdir whose sac stage finished")
    parser.add_argument(
        "--methods",
        help="comma-separated; the first is the reference (default: ours,heuristic_gsp); with --sweep, the "
        "gated methods to sweep, each at every tau, each getting its own tau by the recipe's rule (default: ours)",
    )
    parser.add_argument("--tau", type=float, help="the stop threshold (default: the run's chosen tau)")
    parser.add_argument(
        "--sweep",
        action="store_true",
        help="instead: ours on the validation scenes at every tau of eval.sweep_taus, and the tau the recipe's "
        "rule picks (what the eval stage does before Table I, without the test scenes)",
    )
    parser.add_argument(
        "--against",
        metavar="WORKDIR",
        help="with --sweep: also sweep this other run and compare the two runs' ours, each at its own chosen tau, "
        "paired by validation scene for each training seed",
    )
    parser.add_argument(
        "--scenes", type=int, help="the validation block's first N scenes (default: eval.validation_scenes)"
    )
    parser.add_argument(
        "--plugin",
        action="append",
        default=[],
        metavar="PATH",
        help="a .py file (or module) that registers methods through jpg.eval.methods.register; repeatable",
    )
    parser.add_argument(
        "--gated-max-pushes",
        type=int,
        metavar="N",
        help="the push budget of ours and the other gated methods in this run (not --against's; default: the "
        "recipe's eval.gated_max_pushes): --sweep --gated-max-pushes 8 --against THE_SAME_WORKDIR compares budgets",
    )
    parser.add_argument("--workers", type=int, help="worker processes (default: the recipe's [run] workers)")
    parser.add_argument("--json", help="also write the comparison here")
    parser.add_argument(
        "--plot", metavar="PNG", help="with --sweep: TCR against APC of the sweep (and --against's) as a figure"
    )
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    locks = contextlib.ExitStack()  # one process per workdir: this one and --against's
    try:
        for root in dict.fromkeys(
            [Workdir(args.workdir).root, *([Workdir(args.against).root] if args.against else [])]
        ):
            if root.is_dir():
                locks.enter_context(files_lib.WorkdirLock(root, "python -m jpg.evaluate"))
    except files_lib.BusyError as e:
        locks.close()
        print(f"error: {e}", file=sys.stderr)
        return 2
    with locks:
        try:
            with stop.terminate_as_interrupt():
                return _main(args)
        except KeyboardInterrupt as e:  # Ctrl-C or SIGTERM: the finished episodes are in the cache
            line, code = stop.stopped_line(e, str(Workdir(args.workdir).eval_episodes))
            print(f"\n{line}", file=sys.stderr, flush=True)
            return code


def _main(args) -> int:
    wd = Workdir(args.workdir)
    try:
        if (args.against or args.plot) and not args.sweep:
            raise ValueError(f"{'--against' if args.against else '--plot'} works on sweeps: give --sweep too")
        for spec in args.plugin:
            methods_lib.load_plugin(spec)
        recipe = _workdir_recipe(wd, args, args.gated_max_pushes)
        if args.sweep:
            res = None
            if args.against:  # both runs' sweeps, this one's first
                other = Workdir(args.against)
                other_recipe = _workdir_recipe(other, args)
                res = compare_runs(wd.root, recipe, other.root, other_recipe, not args.no_progress)
                sweep = res["a"]["sweep"]
            else:
                names = [m.strip() for m in (args.methods or REFERENCE).split(",") if m.strip()]
                for m in names:
                    if m not in methods_lib.names() or not methods_lib.get(m).gated:
                        raise ValueError(f"--sweep sweeps gated methods (they stop at tau); {m!r} is not one")
                check_seeds(recipe, wd.root, require_sac=any(methods_lib.get(m).policy for m in names))
                sweeps = {m: validation_sweep(wd.root, recipe, not args.no_progress, method=m) for m in names}
                sweep = sweeps[names[0]]
                for m in names[1:]:
                    print(sweep_text(sweeps[m], recipe.eval.tau_rule, recipe.eval.tau_threshold, m) + "\n")
            first = REFERENCE if args.against else names[0]
            print(sweep_text(sweep, recipe.eval.tau_rule, recipe.eval.tau_threshold, first))
            out = {"block": "validation", "sweep": sweep}
            if not args.against:
                out["sweeps"] = sweeps
            if res is not None:
                print(f"\n--against {args.against}:")
                print(sweep_text(res["b"]["sweep"], other_recipe.eval.tau_rule, other_recipe.eval.tau_threshold))
                print()
                print(compare_runs_text(res))
                out["against"] = res
            if args.json:
                files_lib.write_json(args.json, out)
            if args.plot:
                tau = res["a"]["tau"] if res else choose_tau(sweep, recipe.eval.tau_rule, recipe.eval.tau_threshold)
                curves = [(curve_label(wd.root, recipe), sweep, tau)]
                if res is None and len(sweeps) > 1:  # every method swept, each with its own tau
                    rule, fixed = recipe.eval.tau_rule, recipe.eval.tau_threshold
                    curves = [(m, sw, choose_tau(sw, rule, fixed)) for m, sw in sweeps.items()]
                if res is not None:
                    curves.append((curve_label(other.root, other_recipe), res["b"]["sweep"], res["b"]["tau"]))
                plot_frontier(curves, Path(args.plot), len(recipe.validation_seeds()))
            return 0
        tau = args.tau
        if tau is None:
            tau = json.loads(wd.results.read_text())["tau"]["value"] if wd.results.is_file() else None
        if tau is None:
            raise ValueError("the run has no eval/results.json to take tau from: give --tau")
        result = compare(
            wd.root,
            recipe,
            [m.strip() for m in (args.methods or "ours,heuristic_gsp").split(",") if m.strip()],
            tau,
            args.scenes,
            progress=not args.no_progress,
        )
    except (ConfigError, ValueError, FileNotFoundError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(compare_text(result))
    if args.json:
        files_lib.write_json(args.json, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
