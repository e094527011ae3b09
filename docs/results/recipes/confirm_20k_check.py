"""The 20,000-push runs at 10,000 pushes against the confirmation's shipped 10,000-push policies.

Usage (from the repository root)::

    python docs/results/recipes/confirm_20k_check.py --watch WORKDIR SNAPSHOTS   # beside the training
    python docs/results/recipes/confirm_20k_check.py SNAPSHOTS                   # after it

SNAPSHOTS holds copies of the SAC training checkpoints that
``confirm_20k_train.py WORKDIR`` writes at the chunk where the confirmation's runs ended
(``WORKDIR/ckpt/sac/ours/370`` and ``WORKDIR/ckpt/sac/ours-seed4/372``, the steps of
``docs/results/confirmation/workdir/ckpt/policy/*``), in the same layout:
``SNAPSHOTS/ours/370`` and ``SNAPSHOTS/ours-seed4/372``, each a checkpoint folder that
:mod:`jpg.ckpt` reads as it is. A run keeps only its two newest checkpoints, for about 20 s
each at that point, so ``--watch``, started beside the training, waits for each one and
copies it.

For each run it prints whether the actor and the critic at that chunk are bit-identical to
the shipped policy's (the same seeds, trained from scratch: ``total_steps`` is only the
loop's end), and the checkpoint's size against what the earlier layout, which saved the
replay buffer at its full capacity, would have written.
"""

from __future__ import annotations

import shutil
import sys
import time
from pathlib import Path

import jax
import numpy as np

from jpg import ckpt

BUNDLE = Path(__file__).resolve().parent.parent / "confirmation" / "workdir" / "ckpt" / "policy"
RUNS = ("ours", "ours-seed4")


def same(a, b) -> bool:
    """Two parameter trees of the same structure hold equal arrays (a different structure raises)."""
    return jax.tree_util.tree_all(jax.tree_util.tree_map(np.array_equal, a, b))


def watch(workdir: Path, snapshots: Path, poll_s: float = 1.0) -> None:
    """Copy each run's checkpoint at the shipped policy's chunk into SNAPSHOTS as soon as its
    save has finished (a save renames a whole folder into place, metadata.json included)."""
    wanted = {run: ckpt.metadata(BUNDLE / run)["step"] for run in RUNS}
    while wanted:
        for run, step in list(wanted.items()):
            src = workdir / "ckpt" / "sac" / run / str(step)
            if (src / "metadata.json").is_file():
                shutil.copytree(src, snapshots / run / str(step), dirs_exist_ok=True)
                print(f"{run}: copied chunk {step}", flush=True)
                del wanted[run]
        time.sleep(poll_s)


def main(snapshots: Path) -> None:
    for run in RUNS:
        pm = ckpt.metadata(BUNDLE / run)
        step = pm["step"]
        carry = ckpt.restore(snapshots / run, step=step)["carry"]
        u = ckpt.metadata(snapshots / run, step=step)["user"]
        size = (snapshots / run / str(step) / "state.pkl").stat().st_size
        rows, cap = u["buffer_rows"], u["config"]["agent"]["buffer_size"]
        per_row = sum(a[0].nbytes for a in carry["buf"]["data"].values())
        padded = size + per_row * (cap - rows)
        shipped = ckpt.restore(BUNDLE / run)
        print(
            f"{run}: chunk {u['chunks']}, {u['env_steps']} pushes (shipped policy: chunk {step}, "
            f"{pm['user']['env_steps']} pushes); actor identical: {same(carry['sac']['actor'], shipped['actor'])}, "
            f"critic identical: {same(carry['sac']['critic'], shipped['critic'])}; state.pkl {size:,} bytes "
            f"({rows:,} of {cap:,} buffer rows, {per_row} bytes a row); at full capacity {padded:,} bytes"
        )


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--watch":
        watch(Path(sys.argv[2]), Path(sys.argv[3]))
    elif len(sys.argv) == 2:
        main(Path(sys.argv[1]))
    else:
        sys.exit(__doc__)
