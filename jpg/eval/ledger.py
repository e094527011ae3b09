"""The test ledger: one line for every test table the project reports
(``docs/results/test_ledger.jsonl``), so that nobody, later, has to take on trust how often
the test scenes were looked at.

A line names the models (the sha256 of every checkpoint payload a table used: ``ae``,
``gsp`` and each policy run; ``run`` labels them), the test scenes, the tau rule and tau,
the commit and the date, and, where the scenes were looked at before by other models or by
the same ones, the ``reason``. :func:`problems` is the rule the repository's test holds the
committed ledger to: two different sets of models may share test scenes only when the later
line says why. A rerun with the same models on the same scenes is a reproduction, not a new
look: the pipeline is deterministic, so its episodes are identical, and :func:`append`
records no second line for it (a user who reruns the README's command is never refused).

    python -m jpg.eval.ledger append --workdir RUN [--reason TEXT] [--entry docs/results/X.md]
    python -m jpg.eval.ledger check
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from pathlib import Path

from jpg import files as files_lib
from jpg.workdir import PROJECT_ROOT, Workdir

LEDGER = PROJECT_ROOT / "docs" / "results" / "test_ledger.jsonl"
KEYS = ("date", "entry", "recipe", "models", "scenes", "n", "rule", "tau", "commit", "reason", "episodes")


def read(path: str | Path = LEDGER) -> list[dict]:
    """The ledger's lines (an empty list when there is none yet)."""
    path = Path(path)
    if not path.is_file():
        return []
    out = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}:{i}: not a JSON line ({e})") from None
        missing = [k for k in KEYS if k not in rec]
        if missing:
            raise ValueError(f"{path}:{i}: lacks {', '.join(missing)}; expected the keys {', '.join(KEYS)}")
        out.append(rec)
    return out


def _models_id(models: dict) -> str:
    return json.dumps(models, sort_keys=True)


def _overlap(a: list[int], b: list[int]) -> bool:
    return a[0] <= b[1] and b[0] <= a[1]


def problems(lines: list[dict]) -> list[str]:
    """Where the ledger breaks its rule: a line whose test scenes overlap those of an earlier
    line with other models, or an earlier look by the same models, and that gives no reason."""
    out = []
    for i, line in enumerate(lines):
        if line.get("reason"):
            continue
        for before in lines[:i]:
            if _overlap(line["scenes"], before["scenes"]):
                same = _models_id(line["models"]) == _models_id(before["models"])
                what = "the same models looked at" if same else f"other models ({before['models'].get('run')}) used"
                out.append(
                    f"line {i + 1} ({line['date']}, {line['models'].get('run')}): scenes {line['scenes']} overlap "
                    f"{before['scenes']}, which {what} on {before['date']} (line {lines.index(before) + 1}); "
                    "expected a 'reason'"
                )
                break
    return out


def line_of(results: dict, recipe: str, entry: str | None = None, reason: str | None = None) -> dict:
    """The ledger line of a finished evaluation's ``results.json`` (which records its
    ``models`` and ``commit``)."""
    for k in ("models", "commit", "seeds", "tau"):
        if k not in results:
            raise ValueError(f"results.json lacks '{k}': it was written by code older than the ledger; run eval again")
    seeds = results["seeds"]
    return {
        "date": datetime.date.today().isoformat(),
        "entry": entry,
        "recipe": recipe,
        "models": results["models"],
        "scenes": [seeds[0], seeds[-1]],
        "n": len(seeds),
        "rule": results["tau"]["rule"],
        "tau": results["tau"]["value"],
        "commit": results["commit"],
        "reason": reason,
        "episodes": results.get("episodes_digest"),  # protocol.episodes_digest (None: older code)
    }


def _look(line: dict) -> tuple:
    """What makes two lines the same look: the same models on the same scenes, rule and tau."""
    return (line["models"], line["scenes"], line["rule"], line["tau"])


def reproduction(results: dict, lines: list[dict] | None = None) -> str | None:
    """What the ledger says of a finished Table I: None when no line has its models on its
    scenes (a first look); else which line it reproduces and whether the episodes are
    identical (by ``episodes_digest``), or that the line has no digest to compare."""
    try:
        line = line_of(results, "")
    except (ValueError, KeyError, IndexError):  # older results: nothing to look up
        return None
    lines = read() if lines is None else lines
    for i, before in enumerate(lines, 1):
        if _look(before) != _look(line):
            continue
        if not before.get("episodes") or not line["episodes"]:
            return f"a rerun of the models and scenes of test ledger line {i} ({before['date']}): no digest to compare"
        same = before["episodes"] == line["episodes"]
        verdict = (
            "its episodes are identical" if same else "**its episodes differ** (digest " + line["episodes"][:12] + ")"
        )
        return f"a reproduction of test ledger line {i} ({before['date']}): {verdict}"
    return None


def append(workdir: str | Path, reason: str | None = None, entry: str | None = None, path: str | Path = LEDGER) -> str:
    """Add the line of ``workdir``'s Table I to the ledger; a reproduction (the same models on
    the same scenes, with the same rule and tau) adds nothing. Returns what was done."""
    wd = Workdir(workdir)
    results = json.loads(wd.results.read_text())
    recipe = json.loads(wd.recipe.read_text())["name"]
    line = line_of(results, f"train/{recipe}.toml", entry, reason)
    lines = read(path)
    for before in lines:
        if _look(before) == _look(line):
            return f"a reproduction of line {lines.index(before) + 1} ({before['date']}): nothing added"
    bad = problems([*lines, line])
    if bad:
        raise ValueError(bad[-1] + " (--reason TEXT)")
    files_lib.write_lines(path, [*(json.dumps(x) for x in lines), json.dumps(line)])
    return f"added line {len(lines) + 1}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m jpg.eval.ledger", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    ap = sub.add_parser("append", help="add a finished run's Table I to the ledger")
    ap.add_argument("--workdir", required=True)
    ap.add_argument("--reason", help="why these test scenes were looked at again, if they were")
    ap.add_argument("--entry", help="the results log entry that reports the table")
    ap.add_argument("--ledger", default=str(LEDGER))
    ch = sub.add_parser("check", help="check the ledger's rule")
    ch.add_argument("--ledger", default=str(LEDGER))
    args = parser.parse_args(argv)
    try:
        if args.command == "append":
            print(append(args.workdir, args.reason, args.entry, args.ledger))
            return 0
        lines = read(args.ledger)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    bad = problems(lines)
    for b in bad:
        print(b)
    print(f"{len(lines)} lines, {len(bad)} problems")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
