"""Scoring a GSP on collected data: ``python -m jpg.scoring --workdir RUN --data DIR/data``.

The accuracy, F1, AUC and ECE of a run's encoder + GSP (or the shipped weights') on one
split of a collected data set, over all its attempts and apart by how the scene was pushed.
(Apart from :mod:`jpg.predictor`, which the data collection's policy pushes need, so that
the predictor does not import the data it is scored on.)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from jpg import data as data_lib
from jpg import files as files_lib
from jpg import metrics
from jpg.predictor import GraspPredictor, load_gsp

SCORE_GROUPS = ("all", "unpushed", "random pushes", "policy pushes")


def score(predictor: GraspPredictor, directory: str | Path, split: str = "val", batch: int = 256) -> dict:
    """The predictor's accuracy, F1, AUC and ECE (:func:`jpg.metrics.summary`) on one split of
    a collected data set (:mod:`jpg.data`): over all its attempts, and apart for those
    grasped without a push, after random pushes, and after a policy's pushes (a second
    round's, ``collect.policy_share``). ``{group: {"n", "positives", "accuracy", ...}}``,
    groups without attempts left out."""
    d = data_lib.load(directory, split)
    n = len(d["label"])
    p = np.concatenate(
        [
            predictor(d["rgb"][s : s + batch], d["depth"][s : s + batch], d["mask"][s : s + batch])
            for s in range(0, n, batch)
        ]
    )
    y = d["label"].astype(np.float32)
    pushed, by_policy = d["pushes"] > 0, d["policy"].astype(bool)
    groups = dict(zip(SCORE_GROUPS, (np.ones(n, bool), ~pushed, pushed & ~by_policy, by_policy)))
    return {
        g: {"n": int(m.sum()), "positives": int(y[m].sum()), **metrics.summary(y[m], p[m])}
        for g, m in groups.items()
        if m.any()
    }


def main(argv: list[str] | None = None) -> int:
    """``python -m jpg.scoring``: score a trained run's GSP on a split of a data set."""
    parser = argparse.ArgumentParser(
        prog="python -m jpg.scoring",
        description="Score a run's encoder + GSP on one split of a collected data set (any run's DIR/data): "
        "accuracy, F1, AUC and ECE over all attempts and apart by how the scene was pushed. Choices are made "
        "on the val split; the test split is for reported numbers.",
    )
    parser.add_argument("--workdir", help="a python -m jpg.train workdir (default: the shipped weights)")
    parser.add_argument("--data", required=True, help="a data directory (a run's DIR/data)")
    parser.add_argument("--split", default="val", choices=("train", "val", "test"))
    parser.add_argument("--json", help="also write the scores here")
    args = parser.parse_args(argv)
    try:
        res = score(load_gsp(args.workdir), args.data, args.split)
    except (FileNotFoundError, ValueError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"GSP of {args.workdir or 'the shipped weights'} on the {args.split} split of {args.data}:")
    for g, v in res.items():
        print(
            f"  {g:14s} {v['n']:5d} attempts ({v['positives'] / v['n']:.0%} successes): AUC {v['auc']:.3f}  "
            f"accuracy {v['accuracy']:.3f}  F1 {v['f1']:.3f}  ECE {v['ece']:.3f}"
        )
    if args.json:
        files_lib.write_json(args.json, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
