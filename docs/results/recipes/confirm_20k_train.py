"""Train ours alone, as a recipe of the confirmation's says, on the confirmation run's shipped models.

Usage (from the repository root; WORKDIR is made, or resumed where a run was cut off):

    python docs/results/recipes/confirm_20k_train.py WORKDIR [--recipe RECIPE]

RECIPE is ``confirm_20k.toml`` beside this script unless given: any recipe whose base is
``train/confirm.toml`` and which changes only ours' SAC (``[sac]``, ``training_seeds``).

WORKDIR starts as a copy of ``docs/results/confirmation/workdir`` (its autoencoder, GSP and
policies) without ours' SAC runs, and this script trains ours' runs of the recipe's training
seeds (3 and 4) from scratch, two at a time, with the sac stage's own function. Why not
``python -m jpg.train --stages sac``: that stage also retrains sac_no_gsp, and the confirmation
bundle does not hold SAC training states to continue from (only the actors), so it would cost
twice the time for runs this comparison does not use. The sac_no_gsp actors stay as shipped.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

from jpg import files as files_lib
from jpg import stages
from jpg.config import to_dict
from jpg.executor import Executor, RunConfig
from jpg.recipe import load_recipe
from jpg.sim.config import resolve_scene
from jpg.workdir import Workdir

HERE = Path(__file__).resolve().parent
BUNDLE = HERE.parent / "confirmation" / "workdir"


def _without_ours(folder: str, names: list[str]) -> list[str]:
    """copytree's ignore: ours' runs under ``sac/`` and ``ckpt/policy/`` (this script trains them)."""
    return [n for n in names if n.startswith("ours")] if Path(folder).name in ("sac", "policy") else []


def main(workdir: Path, recipe_path: Path = HERE / "confirm_20k.toml") -> None:
    recipe = load_recipe(recipe_path)
    if not workdir.exists():
        shutil.copytree(BUNDLE, workdir, ignore=_without_ours)
        files_lib.write_json(Workdir(workdir).recipe, to_dict(recipe))
    wd = Workdir(workdir)
    mean, std = stages._latent_norm(wd)
    specs = recipe.sac_runs("ours")
    scene = str(resolve_scene(recipe.collect.scene))
    jobs = [(scene, r.cfg, r.name, str(wd.root), None, mean, std, True, i) for i, r in enumerate(specs)]
    with Executor(RunConfig(executor="local", workers=len(jobs))) as ex:
        for r, res in zip(specs, ex.map(stages._train_policy, jobs)):
            s = res["summary"]
            print(f"{r.name}: {s['env_steps']} pushes, last fifth grasp success {s['grasp_success_last_fifth']:.3f}")


if __name__ == "__main__":
    args = sys.argv[1:]
    if len(args) == 3 and args[1] == "--recipe":
        main(Path(args[0]), Path(args[2]))
    elif len(args) == 1:
        main(Path(args[0]))
    else:
        sys.exit(__doc__)
