"""``python -m jpg.train``: every stage of a recipe, each resumable, outputs under a workdir.

Stages: ``collect`` (labelled grasp attempts), ``ae`` (the autoencoder), ``gsp`` (the
grasp-success predictor), ``sac`` (two push policies: ours, rewarded by the GSP, and the
``sac_no_gsp`` baseline) and ``eval`` (Table I on held-out scenes). A finished stage
leaves ``WORKDIR/stages/<stage>.json`` and is skipped when the command runs again; an
interrupted one continues from what it saved. Changing a recipe section that a finished
stage used is refused (the results would no longer match the recipe); sections of
stages still to run may change.

The workdir's layout is :mod:`jpg.workdir`'s (``python -m jpg.train --help`` prints it).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

from jpg import ckpt, data, stop
from jpg import files as files_lib
from jpg import workdir as layout
from jpg.config import ConfigError, from_dict, to_dict
from jpg.eval import methods as methods_lib
from jpg.eval import report as eval_report
from jpg.executor import Executor, RunConfig, WorkerError
from jpg.recipe import Recipe, check_methods, check_name, load_recipe
from jpg.recipe import check as check_recipe
from jpg.stages import STAGE_FUNCS, STAGES, StageClock, _check_unchanged
from jpg.workdir import Workdir

__all__ = ["STAGES", "Recipe", "load_recipe", "main", "run", "to_dict"]


def run(recipe: Recipe, workdir: Path, stages=STAGES, progress: bool = True, force: bool = False) -> dict:
    """Run ``stages`` in order, skipping finished ones; return each stage's report.

    With ``[run] executor = "ray"``, Ray is started (or the cluster joined) before anything
    is written, so an address nobody answers at fails at once (``ConnectionError``).
    """
    wd = Workdir(workdir)
    now = to_dict(recipe)
    stages = tuple(stages)
    if "eval" in stages:  # before hours of training: every column of Table I must be registered
        check_methods(recipe)
    for i, stage in enumerate(stages):  # each stage reads what the ones before it wrote
        need = [s for s in STAGES[: STAGES.index(stage)] if s not in stages[:i] and not wd.stage_done(s).is_file()]
        if need:
            raise ConfigError(
                f"stage '{stage}' needs the stage(s) {', '.join(need)} finished in {wd.root} first; "
                f"run them too (--stages {','.join([*need, stage])}), or give the workdir of a run that has them"
            )
    if not force:
        _check_unchanged(wd, now)
    check_recipe(recipe, wd.root)  # the rules that need the workdir (its SAC runs' seeds, policy_run)
    reports = {}
    with Executor(recipe.run) as ex, contextlib.ExitStack() as hold:  # Ray once for the whole run
        if ex.kind == "ray" and stages:
            ex.ray()
        wd.root.mkdir(parents=True, exist_ok=True)
        hold.enter_context(files_lib.WorkdirLock(wd.root, "python -m jpg.train"))  # one run per workdir
        if not force:  # again, now that no other run can write it
            _check_unchanged(wd, now)
        files_lib.write_json(wd.recipe, now)
        for stage in stages:
            done = wd.stage_done(stage)
            if done.is_file():
                reports[stage] = json.loads(done.read_text())
                print(f"[{stage}] finished earlier, skipped ({done})")
                continue
            print(f"[{stage}] running")
            files_lib.write_json(wd.stage_started(stage), {"recipe": now})
            with StageClock(wd.stage_clock(stage)) as clock:
                report = STAGE_FUNCS[stage](recipe, wd.root, progress=progress, executor=ex)
            report["wall_seconds"], report["processes"] = clock.total(), clock.processes
            report["code"] = clock.codes  # jpg's sources (code_version) of every process that ran it
            report["recipe"] = now  # what it ran with, compared on every rerun (_check_unchanged)
            files_lib.write_json(done, report)
            wd.stage_clock(stage).unlink()  # the report holds it now; a rerun of the stage starts at 0
            wd.stage_started(stage).unlink(missing_ok=True)
            reports[stage] = report
            print(f"[{stage}] done: {json.dumps(report)[:300]}")
    return reports


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m jpg.train",
        description=textwrap.fill(
            "Train and evaluate everything a recipe describes, stage by stage: collect (labelled grasp attempts), "
            "ae (autoencoder), gsp (grasp-success predictor), sac (our GSP-rewarded push policy and the "
            "sac_no_gsp baseline), eval (Table I on held-out scenes: eval/results.json, report.md, figures/). "
            "Each stage writes under --workdir; a finished stage is skipped and an interrupted one resumes "
            "when you run the command again. The run ends by printing Table I."
        ),
        epilog=(
            "recipes: train/smoke.toml (tiny, ~1-2 min), train/default.toml (one 2-core machine),\n"
            "train/paper.toml (the paper's scale). The workdir ends up with:\n"
            + layout.__doc__.split("::")[1].split("``<policy>``")[0].rstrip()
            + "\n"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--recipe", default="train/default.toml", help="recipe TOML (default: train/default.toml)")
    parser.add_argument("--workdir", default=None, help="output folder (default: runs/<recipe name>)")
    parser.add_argument("--stages", default=",".join(STAGES), help=f"comma-separated subset of {','.join(STAGES)}")
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="worker processes (default: the recipe's [run] workers; 0 = CPU count)",
    )
    parser.add_argument(
        "--executor", choices=("local", "ray"), default=None, help="where the parallel stages run (default: [run])"
    )
    parser.add_argument("--address", default=None, help="ray: 'auto' or host:port of a running cluster")
    parser.add_argument("--no-progress", action="store_true", help="hide progress bars")
    parser.add_argument("--force", action="store_true", help="go on in a workdir made by another recipe")
    parser.add_argument(
        "--plugin",
        action="append",
        default=[],
        metavar="FILE",
        help="a .py file (or module) registering methods (jpg.eval.methods.register) that the recipe's "
        "eval.methods may name: they reach Table I; repeatable",
    )
    args = parser.parse_args(argv)
    try:
        for spec in args.plugin:
            methods_lib.load_plugin(spec)
        recipe = load_recipe(args.recipe)
        if args.workers is not None:
            if args.workers < 0:
                raise ConfigError(f"--workers must be 0 (one per CPU) or more, got {args.workers}")
            run_cfg = to_dict(replace(recipe.run, workers=args.workers))
            recipe = replace(recipe, run=from_dict(RunConfig, run_cfg, source="--workers"))
        if args.executor is not None or args.address is not None:
            address = args.address if args.address is not None else recipe.run.address
            run_cfg = replace(recipe.run, executor=args.executor or recipe.run.executor, address=address)
            recipe = replace(recipe, run=from_dict(RunConfig, to_dict(run_cfg), source="--executor/--address"))
        stages = [s.strip() for s in args.stages.split(",") if s.strip()]
        if not stages:
            raise ConfigError(f"--stages names no stage ({args.stages!r}); expected a subset of {','.join(STAGES)}")
        bad = [s for s in stages if s not in STAGES]
        if bad:
            raise ConfigError(f"--stages: unknown stage(s) {bad}; expected a subset of {list(STAGES)}")
    except (ConfigError, FileNotFoundError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not args.workdir:
        try:
            check_name(recipe, source=args.recipe)
        except ConfigError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    wd = Workdir(args.workdir if args.workdir else Path("runs") / recipe.name)
    try:
        with stop.terminate_as_interrupt():
            reports = run(recipe, wd.root, stages, progress=not args.no_progress, force=args.force)
    except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM (a scheduler, timeout, docker stop): saved work is kept
        line, code = stop.stopped_line(e, str(wd.root))
        print(f"\n{line}", file=sys.stderr, flush=True)
        return code
    except (ConnectionError, files_lib.BusyError, ConfigError, ckpt.CheckpointError, data.DataError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except WorkerError as e:  # a worker that cannot start, or workers that keep dying: the stage stopped
        print(f"error: {e}", file=sys.stderr)
        return 1
    if wd.results.is_file() and "eval" in reports:
        results = json.loads(wd.results.read_text())
        print("\nTable I (this run; 95% intervals) beside the paper's reported figures:\n")
        print(eval_report.table(results))
        print(f"\nreport: {wd.report}")
    elif "gsp" in reports and "test" in reports["gsp"]:
        t = reports["gsp"]["test"]
        print(
            f"GSP on the test split ({reports['gsp']['sizes']['test']} attempts): "
            + ", ".join(
                f"{k} {eval_report.fig_text(t[key], '.3f')}"
                for k, key in (("accuracy", "accuracy"), ("F1", "f1"), ("AUC", "auc"))
            )
            + f", ECE {eval_report.fig_text(t['ece'], '.3f')}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
