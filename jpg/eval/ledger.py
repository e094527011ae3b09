"""The test ledger: one line for every look at the test scenes (``docs/results/test_ledger.jsonl``),
so that nobody, later, has to take on trust how often they were looked at.

A line names the models (the sha256 of every checkpoint payload a table used: ``ae``,
``gsp`` and each policy run; ``run`` labels them), the test scenes, the tau rule and tau,
the analysis commit, digests of the episodes and of the results, the date, and what kind
of look it was (``look``, one of :data:`LOOKS`), with an optional ``note``.

The ledger is not voluntary. Test episodes are read only inside :func:`test_look` (the
episode runner refuses test scenes outside it), and :func:`test_look` records its line when
the table is made: the eval stage, ``python -m jpg.train``, a script calling
:func:`jpg.eval.protocol.evaluate`, or one reading cached episodes. Before any test episode
is read, a look by other models at scenes that earlier lines used is refused, unless it is
the same recipe again (a reproduction) or is declared a regression check (``[eval] look``).
A look whose episodes and results are those of an earlier line adds nothing: a user who
reruns the README's command on the same machine gets the same table and no new line.

The ledger written is ``$JPG_TEST_LEDGER`` when set (the tests set it), else the project's
when the code runs from a checkout; every look is also kept in the run's own
``eval/test_looks.jsonl``.

    python -m jpg.eval.ledger check          # the rule, and that every test table in the docs is in it
    python -m jpg.eval.ledger append --workdir RUN [--look KIND] [--note TEXT] [--entry docs/results/X.md]
"""

from __future__ import annotations

import argparse
import contextlib
import contextvars
import datetime
import hashlib
import json
import os
import re
import sys
from pathlib import Path

from jpg import files as files_lib
from jpg.workdir import PROJECT_ROOT, Workdir

LEDGER = PROJECT_ROOT / "docs" / "results" / "test_ledger.jsonl"
KEYS = (
    "date",
    "entry",
    "recipe",
    "models",
    "scenes",
    "n",
    "rule",
    "tau",
    "commit",
    "look",
    "note",
    "episodes",
    "results",
)
LOOKS = {
    "first look": "these models' first look at test scenes, and scenes no earlier line used",
    "further look": "models with an earlier line, again (another rule, tau or block); no other models' scenes",
    "reproduction": "the same recipe (or models) again on scenes its earlier line used",
    "reanalysis": "the episodes of an earlier line (the same digest) read again by other analysis code or rule",
    "regression check": "a check of the code on scenes other models used; declared, never a new result",
    "shared block": "a first look on the block every recipe shared, recorded before the ledger had kinds",
}
GIVEN = ("auto", "regression check")  # what a recipe or a caller may declare; the rest is found
SHARED_UNTIL = "2026-12-17"  # "shared block" is a kind of the lines of that time only
RESULTS_VOLATILE = ("seconds", "calibration", "ledger")  # results.json's keys that a look's digest leaves out


class Refused(ValueError):
    """A look at test scenes that the ledger's rule does not allow."""


def path() -> Path | None:
    """The ledger looks are written to: ``$JPG_TEST_LEDGER``, else the project's (None outside a checkout)."""
    env = os.environ.get("JPG_TEST_LEDGER")
    if env:
        return Path(env)
    return LEDGER if LEDGER.parent.is_dir() else None


def read(at: str | Path | None = LEDGER) -> list[dict]:
    """The ledger's lines (an empty list when there is none yet)."""
    if at is None or not Path(at).is_file():
        return []
    at = Path(at)
    out = []
    for i, line in enumerate(at.read_text().splitlines(), 1):
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as e:
            raise ValueError(f"{at}:{i}: not a JSON line ({e})") from None
        missing = [k for k in KEYS if k not in rec]
        if missing:
            raise ValueError(f"{at}:{i}: lacks {', '.join(missing)}; expected the keys {', '.join(KEYS)}")
        out.append(rec)
    return out


def _models_key(m: dict) -> str:
    """What names a line's models: their checkpoints' sha256 (the same in any workdir), or
    ``run``, the label, for lines of code that recorded no sha256."""
    shas = {k: m.get(k) for k in ("ae", "gsp", "policies")}
    return json.dumps(shas if any(shas.values()) else {"run": m.get("run")}, sort_keys=True)


def _same_models(a: dict, b: dict) -> bool:
    return _models_key(a) == _models_key(b)


def _overlap(a: list[int], b: list[int]) -> bool:
    return a[0] <= b[1] and b[0] <= a[1]


def _look(line: dict) -> tuple:
    """What makes two lines the same look: the same models on the same scenes, rule and tau."""
    return (_models_key(line["models"]), line["scenes"], line["rule"], line["tau"])


def kind_of(line: dict, before: list[dict]) -> str | None:
    """The look ``line`` is, after the lines ``before``: a kind of :data:`LOOKS`, or None when
    it repeats one of them (the same episodes and results) and adds nothing. A look declared
    a regression check (``line["look"]``) is one; any other is found from the lines before,
    and where the rule allows it only when declared (other models on scenes earlier lines
    used, not the same recipe again), :class:`Refused` says why."""
    same_eps = [b for b in before if line["episodes"] and b["episodes"] == line["episodes"]]
    if line["results"] and any(b["results"] == line["results"] and _look(b) == _look(line) for b in same_eps):
        return None
    if line.get("look") == "regression check":
        return "regression check"
    if same_eps:
        return "reanalysis"
    mine = [b for b in before if _same_models(b["models"], line["models"])]
    used = [b for b in before if _overlap(b["scenes"], line["scenes"])]
    others = [b for b in used if not _same_models(b["models"], line["models"])]
    if any(_look(b) == _look(line) for b in mine):
        return "reproduction"
    if not others:
        return "further look" if mine else "first look"
    if any(b["recipe"] == line["recipe"] for b in used) or any(b in mine for b in used):
        return "reproduction"
    b = others[0]
    raise Refused(
        f"test scenes {line['scenes'][0]}-{line['scenes'][1]} overlap {b['scenes'][0]}-{b['scenes'][1]}, which other "
        f"models ({b['models'].get('run')}, {b['recipe']}) used on {b['date']} (test ledger line "
        f"{before.index(b) + 1}): a first look there is not a new result. Give the recipe a test block no line "
        'has used ([seeds] test), or declare the look: [eval] look = "regression check" (--look on the command line)'
    )


def problems(lines: list[dict]) -> list[str]:
    """Where the committed ledger breaks its rule: a line whose ``look`` is not one of
    :data:`LOOKS`, or is not what the lines before it make it (a "regression check" may be
    declared anywhere; "shared block" only on lines of its time), or repeats an earlier line."""
    out = []
    for i, line in enumerate(lines):
        where = f"line {i + 1} ({line['date']}, {line['models'].get('run')})"
        kind = line["look"]
        if kind not in LOOKS:
            out.append(f"{where}: look {kind!r} is not one of {', '.join(LOOKS)}")
            continue
        if kind == "regression check" or (kind == "shared block" and line["date"] <= SHARED_UNTIL):
            continue
        try:
            found = kind_of(dict(line, look="auto"), lines[:i])
        except Refused as e:
            out.append(f"{where}: says {kind!r}, but {e}")
            continue
        if found is None:
            out.append(f"{where}: repeats an earlier line (the same episodes and results)")
        elif found != kind and not (kind == "reproduction" and found == "further look"):
            out.append(f"{where}: says {kind!r}; the lines before it make it {found!r}")
    return out


def results_digest(results: dict) -> str:
    """A sha256 of a table's results, less the keys that vary from run to run (time taken),
    as results.json holds them (an undefined figure null): the same from the dict and the file."""
    body = files_lib.finite({k: v for k, v in results.items() if k not in RESULTS_VOLATILE})
    return hashlib.sha256(json.dumps(body, sort_keys=True, allow_nan=False).encode()).hexdigest()


def line_of(results: dict, recipe: str, entry: str | None = None, look: str = "auto", note: str | None = None) -> dict:
    """The ledger line of a finished table (results.json's dict, which records its
    ``models``, ``commit`` and ``episodes_digest``); ``look`` is found when it is recorded."""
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
        "look": look,
        "note": note,
        "episodes": results.get("episodes_digest"),  # protocol.episodes_digest
        "results": results_digest(results),
    }


def record(line: dict, at: str | Path | None = None, workdir: str | Path | None = None) -> str:
    """Add ``line`` (:func:`line_of`) to the ledger ``at`` (default :func:`path`) and to
    ``workdir``'s own record, with its kind found (:func:`kind_of`); a repeat adds nothing.
    Returns what was done; :class:`Refused` when the rule refuses the look."""
    at = path() if at is None else Path(at)
    lines = read(at)
    given = line.get("look", "auto")
    if given not in GIVEN:
        raise ValueError(f"look {given!r} cannot be declared: only {', '.join(GIVEN)} (the other kinds are found)")
    kind = kind_of(line, lines)
    if kind is None:
        n = next(
            i for i, b in enumerate(lines, 1) if b["episodes"] == line["episodes"] and b["results"] == line["results"]
        )
        return (
            f"a repeat of test ledger line {n} ({lines[n - 1]['date']}: the same episodes and results), nothing added"
        )
    line = dict(line, look=kind)
    if workdir is not None:
        own = Workdir(workdir).root / "eval" / "test_looks.jsonl"
        files_lib.write_lines(
            own, [*own.read_text().splitlines(), json.dumps(line)] if own.is_file() else [json.dumps(line)]
        )
    if at is None:
        return f"a {kind}, kept in the run's eval/test_looks.jsonl (no project ledger outside a checkout)"
    files_lib.write_lines(at, [*(json.dumps(x) for x in lines), json.dumps(line)])
    shown = at.resolve().relative_to(PROJECT_ROOT) if at.resolve().is_relative_to(PROJECT_ROOT) else at
    return f"a {kind}, line {len(lines) + 1} of the test ledger {shown}"


# ---------------------------------------------------------------- the gate on test episodes
_OPEN: contextvars.ContextVar[dict | None] = contextvars.ContextVar("jpg_test_look", default=None)


def admit(models: dict, recipe: str, scenes: list[int], look: str = "auto", at: str | Path | None = None) -> None:
    """Refuse, before any test episode is read, a look the rule does not allow (other models
    on used scenes, not the same recipe, not declared a regression check)."""
    probe = {"models": models, "recipe": recipe, "scenes": scenes, "rule": None, "tau": None}
    kind_of({**probe, "look": look, "episodes": None, "results": None}, read(path() if at is None else at))


@contextlib.contextmanager
def test_look(workdir: str | Path, models: dict, recipe: str, scenes: list[int], look: str = "auto"):
    """The only place test episodes are read (:func:`jpg.eval.episodes.run_jobs` refuses them
    elsewhere). Refused at once when the rule does not allow the look; yields a dict whose
    ``"results"`` the caller sets to the finished table, which is then recorded
    (:func:`record`; its message in ``"recorded"``). Nothing is recorded when the body fails."""
    if look not in GIVEN:
        raise ValueError(f"look {look!r} cannot be declared: only {', '.join(GIVEN)} (the other kinds are found)")
    admit(models, recipe, scenes, look)
    state = {"workdir": str(Path(workdir).resolve()), "results": None, "recorded": None}
    token = _OPEN.set(state)
    try:
        yield state
    finally:
        _OPEN.reset(token)
    if state["results"] is None:
        raise RuntimeError("a test look ended without its results: set look['results'] to the finished table")
    state["recorded"] = record(line_of(state["results"], recipe, look=look), workdir=workdir)


def check_open(workdir: str | Path, what: str) -> None:
    """Raise unless a :func:`test_look` for ``workdir`` is open (``what``: the test jobs asked for)."""
    state = _OPEN.get()
    if state is None or state["workdir"] != str(Path(workdir).resolve()):
        raise RuntimeError(
            f"{what} are test scenes: they are read only inside jpg.eval.ledger.test_look(...), which records "
            "the look in the test ledger (jpg.eval.protocol.evaluate opens it)"
        )


# ---------------------------------------------------------------- the docs
_TEST_RANGE = re.compile(r"\b(3,?\d{3},?\d{3})\s*[-\u2013]\s*(3,?\d{3},?\d{3})\b")
_CITE = re.compile(r"ledger,? lines? (\d+)")
_TEST_WORDS = re.compile(r"test scenes|test table|Table I\b|test block|test episodes", re.I)
_NOT_TEST = re.compile(r"untouched", re.I)


def test_tables(text: str) -> list[int]:
    """The (1-based) first lines of the markdown tables in ``text`` that report test figures:
    a table whose header, or the two lines of text above it, speak of test scenes, Table I,
    the test block or test episodes (and not of leaving them untouched)."""
    rows = text.splitlines()
    out = []
    for i, row in enumerate(rows):
        if row.startswith("|") and (i == 0 or not rows[i - 1].startswith("|")):
            above = " ".join([r for r in rows[max(0, i - 6) : i] if r.strip()][-2:])
            if _TEST_WORDS.search(above + " " + row) and not _NOT_TEST.search(above):
                out.append(i + 1)
    return out


def docs_problems(lines: list[dict], root: Path = PROJECT_ROOT) -> list[str]:
    """Where the docs report test figures the ledger does not hold. Every markdown file of
    ``docs/results/`` and the README that has a test table (:func:`test_tables`) or names a
    range of test scenes (3,000,000-3,999,999) must be a line's ``entry``, lie in the folder
    of one (a results bundle), or cite a line ("ledger line N"); each range it names must lie
    within the scenes of a line; every line's ``entry`` must exist."""
    out = []
    entries = {x["entry"] for x in lines if x["entry"]}
    for e in sorted(entries):
        if not (root / e).is_file():
            out.append(f"the ledger names {e}, which does not exist")
    bundles = {Path(e).parent.as_posix() for e in entries if Path(e).name == "README.md"}
    for f in [root / "README.md", *sorted((root / "docs" / "results").rglob("*.md"))]:
        if not f.is_file():
            continue
        text = f.read_text()
        rel = f.relative_to(root).as_posix()
        ranges = [(int(a.replace(",", "")), int(b.replace(",", ""))) for a, b in _TEST_RANGE.findall(text)]
        ranges = [r for r in ranges if 3_000_000 <= r[0] <= r[1] <= 3_999_999 and r[1] - r[0] < 900_000]
        tables = test_tables(text)
        if not ranges and not tables:
            continue
        cited = [int(n) for n in _CITE.findall(text) if 1 <= int(n) <= len(lines)]
        if rel not in entries and Path(rel).parent.as_posix() not in bundles and not cited:
            what = f"a test table (line {tables[0]})" if tables else f"test scenes {ranges[0][0]}-{ranges[0][1]}"
            out.append(f"{rel} has {what} but is no line's entry, in no entry's folder, and cites no ledger line")
        for lo, hi in ranges:
            if not any(x["scenes"][0] <= lo and hi <= x["scenes"][1] for x in lines):
                out.append(f"{rel} names test scenes {lo}-{hi}, which no line of the ledger covers")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m jpg.eval.ledger", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    ap = sub.add_parser("append", help="record a finished run's Table I (one its eval stage could not record)")
    ap.add_argument("--workdir", required=True)
    ap.add_argument("--look", default="auto", choices=GIVEN, help="declare a regression check (the rest is found)")
    ap.add_argument("--note", help="what the look was for, in words")
    ap.add_argument("--entry", help="the results log entry that reports the table")
    ap.add_argument("--ledger", help="default: $JPG_TEST_LEDGER, else the project's")
    ch = sub.add_parser("check", help="check the ledger's rule and that the docs' test tables are in it")
    ch.add_argument("--ledger", default=str(LEDGER))
    args = parser.parse_args(argv)
    try:
        if args.command == "append":
            wd = Workdir(args.workdir)
            results = json.loads(wd.results.read_text())
            name = json.loads(wd.recipe.read_text())["name"]
            line = line_of(results, f"train/{name}.toml", args.entry, args.look, args.note)
            print(record(line, args.ledger, workdir=wd.root))
            return 0
        lines = read(args.ledger)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    bad = problems(lines) + (docs_problems(lines) if Path(args.ledger).resolve() == LEDGER.resolve() else [])
    for b in bad:
        print(b)
    print(f"{len(lines)} lines, {len(bad)} problems")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
