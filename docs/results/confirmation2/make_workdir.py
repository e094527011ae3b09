"""Start the second confirmation's workdir from the first confirmation's trained models.

Usage (from the repository root):

    python docs/results/confirmation2/make_workdir.py WORKDIR
    python -m jpg.train --recipe train/confirm2.toml --workdir WORKDIR

``train/confirm2.toml`` changes only the pusher and the evaluation, so its collect, ae and gsp
stages are the first confirmation's: WORKDIR becomes a copy of ``docs/results/confirmation/workdir``
with those three stages' records, the autoencoder and GSP checkpoints, the latents' normalisation
and their figures, and nothing of its SAC runs or its evaluation. ``python -m jpg.train`` then
skips the three finished stages (it checks that the recipe's sections they used are unchanged)
and runs ``sac`` and ``eval``. Refuses a WORKDIR that exists (a started run resumes with
``python -m jpg.train`` alone).
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

BUNDLE = Path(__file__).resolve().parent.parent / "confirmation" / "workdir"
KEEP = [
    "stages/collect.json",
    "stages/ae.json",
    "stages/gsp.json",
    "data/manifest.json",
    "ckpt/ae",
    "ckpt/gsp",
    "gsp",
    "figures/ae_loss.png",
    "figures/gsp_accuracy.png",
    "figures/gsp_reliability.png",
]


def make(workdir: Path, bundle: Path = BUNDLE) -> None:
    if workdir.exists():
        raise SystemExit(f"{workdir} exists: resume it with python -m jpg.train, or give a new folder")
    missing = [k for k in KEEP if not (bundle / k).exists()]
    if missing:
        raise SystemExit(f"{bundle} lacks {', '.join(missing)}: is this a checkout of the repository?")
    for k in KEEP:
        src, dst = bundle / k, workdir / k
        dst.parent.mkdir(parents=True, exist_ok=True)
        (shutil.copytree if src.is_dir() else shutil.copy2)(src, dst)
    print(f"{workdir}: the first confirmation's collect, ae and gsp stages; next:")
    print(f"  python -m jpg.train --recipe train/confirm2.toml --workdir {workdir}")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    make(Path(sys.argv[1]))
