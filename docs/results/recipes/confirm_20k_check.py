"""The 20,000-push runs at 10,000 pushes against the confirmation's shipped 10,000-push policies.

Usage (from the repository root)::

    python docs/results/recipes/confirm_20k_check.py --watch WORKDIR SNAPSHOTS   # beside the training
    python docs/results/recipes/confirm_20k_check.py SNAPSHOTS                   # after it

SNAPSHOTS holds copies of the SAC training checkpoints that
``confirm_20k_train.py WORKDIR`` writes at the chunk where the confirmation's runs ended
(``WORKDIR/ckpt/sac/ours/370`` and ``WORKDIR/ckpt/sac/ours-seed4/372``, the steps of
``docs/results/confirmation/workdir/ckpt/policy/*``), named ``ours-370`` and
``ours-seed4-372``. A run keeps only its two newest checkpoints, for about 20 s each at that
point, so ``--watch``, started beside the training, waits for each one and copies it.

For each run it prints whether the actor and the critic at that chunk are bit-identical to
the shipped policy's (the same seeds, trained from scratch: ``total_steps`` is only the
loop's end), and the checkpoint's size against what the earlier layout, which saved the
replay buffer at its full capacity, would have written.
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from jpg import ckpt

BUNDLE = Path(__file__).resolve().parent.parent / "confirmation" / "workdir" / "ckpt" / "policy"


def same(a: dict, b: dict) -> bool:
    """Two parameter trees with the same keys hold equal arrays."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    return np.array_equal(a, b)


def watch(workdir: Path, snapshots: Path, poll_s: float = 1.0) -> None:
    """Copy each run's checkpoint at the shipped policy's chunk into SNAPSHOTS as soon as its
    save has finished (a save renames a whole folder into place, metadata.json included)."""
    snapshots.mkdir(parents=True, exist_ok=True)
    wanted = {run: ckpt.metadata(BUNDLE / run)["step"] for run in ("ours", "ours-seed4")}
    while wanted:
        for run, step in list(wanted.items()):
            src = workdir / "ckpt" / "sac" / run / str(step)
            if (src / "metadata.json").is_file():
                shutil.copytree(src, snapshots / f"{run}-{step}", dirs_exist_ok=True)
                print(f"{run}: copied chunk {step}", flush=True)
                del wanted[run]
        time.sleep(poll_s)


def main(snapshots: Path) -> None:
    for run in ("ours", "ours-seed4"):
        pm = ckpt.metadata(BUNDLE / run)
        snap = snapshots / f"{run}-{pm['step']}"
        with tempfile.TemporaryDirectory() as tmp:  # ckpt.restore reads a run's folder of steps
            shutil.copytree(snap, Path(tmp) / str(pm["step"]))
            carry = ckpt.restore(tmp)["carry"]
        u = json.loads((snap / "metadata.json").read_text())["user"]
        size = (snap / "state.pkl").stat().st_size
        rows, cap = u["buffer_rows"], u["config"]["agent"]["buffer_size"]
        per_row = sum(a[0].nbytes for a in carry["buf"]["data"].values())
        padded = size + per_row * (cap - rows)
        shipped = ckpt.restore(BUNDLE / run)
        print(
            f"{run}: chunk {u['chunks']}, {u['env_steps']} pushes (shipped policy: chunk {pm['step']}, "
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
