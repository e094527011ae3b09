"""A finished evaluation as one typed record: :class:`Results` (what ``eval/results.json`` holds).

:func:`jpg.eval.protocol.evaluate` returns one; the eval stage adds the GSP's calibration
and the time taken, writes :meth:`Results.to_json` and renders the report from it.
:meth:`Results.from_json` reads a results.json back (or its dict), refusing a file that is
not one with an error that names what is missing or unknown; a file written by older code,
which lacks the fields added since, reads with those fields ``None``.

Each field's content is documented where it is computed (``jpg.eval.protocol``,
``jpg.eval.stats``, ``jpg.eval.yardstick``) and in docs/evaluation.md.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from jpg import files as files_lib

REQUIRED = ("methods", "seeds", "tau")  # what every results.json has held, since the first


@dataclass
class Results:
    """Table I and everything beside it (see the module docstring)."""

    methods: dict  # {method: {tcr, gsr, apc, psr, ci, episodes, ...}}: Table I, each at its own tau
    seeds: list  # the test scenes
    tau: dict  # ours' tau: {value, rule, validation_scenes, sweep}
    per_seed: list | None = None  # each training seed's table
    training_seeds: list | None = None
    seed_blocks: dict | None = None  # the recipe's train / validation / test blocks
    validation_seeds: list | None = None  # [first, last] of the validation scenes tau was chosen on
    tau_per_method: dict | None = None  # every gated method's own tau by the recipe's rule
    frontier: dict | None = None  # every gated method's validation sweep: [{tau, tcr, apc, n}]
    at_ours_tau: dict | None = None  # the other gated methods at ours' tau
    tau_choices: dict | None = None  # each gated method's tau by every rule
    at_max_tcr: dict | None = None  # each gated method at its own max-TCR tau, against ours
    frontier_gap: dict | None = None  # ours against each frontier at matched pushes
    psr_by_p: dict | None = None  # PSR by the P a push starts from
    retry: dict | None = None  # the retry protocol's table
    paired: dict | None = None  # ours against each method on the same scenes
    max_pushes: int | None = None
    gated_max_pushes: int | None = None
    budgets: dict | None = None  # the gated methods at other budgets, on validation scenes
    paper: dict | None = None  # the paper's reported figures
    at_grasp: dict | None = None  # P before each grasp against its outcome
    strata: dict | None = None  # TCR by where the methods can differ
    cases: dict | None = None  # the hand-built cases
    models: dict | None = None  # the sha256 of every checkpoint the table used (the test ledger's)
    privileged: list | None = None  # the methods that read simulator state (Method.privileged)
    commit: str | None = None  # the analysis code
    episodes_digest: str | None = None  # a sha256 of Table I's test episodes
    ledger: str | None = None  # what the test ledger made of this look
    calibration: dict | None = None  # the GSP's calibration (added by the eval stage)
    seconds: float | None = None  # the eval stage's time
    # ours' episode drawn in the filmstrip (frames included in memory; to_json keeps the rest)
    filmstrip: dict | None = field(default=None, repr=False)

    def to_json(self) -> dict:
        """results.json's dict: every field, undefined figures (NaN) as null, no frames."""
        out = asdict(self)
        if self.filmstrip is not None:
            out["filmstrip"] = {k: v for k, v in self.filmstrip.items() if k != "frames"}
        return files_lib.finite(json.loads(json.dumps(out, default=_plain)))

    @classmethod
    def from_json(cls, source: dict | str | Path) -> Results:
        """A results.json (its path or its dict) as :class:`Results`; ``ValueError`` names what is wrong."""
        where = str(source) if isinstance(source, (str, Path)) else "results"
        data = json.loads(Path(source).read_text()) if isinstance(source, (str, Path)) else source
        if not isinstance(data, dict):
            raise ValueError(f"{where}: a results.json holds an object, got {type(data).__name__}")
        missing = [k for k in REQUIRED if k not in data]
        if missing:
            raise ValueError(f"{where}: lacks {', '.join(missing)}; not a results.json of python -m jpg.train")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(
                f"{where}: unknown keys {', '.join(unknown)} (written by newer code?); expected some of "
                f"{', '.join(sorted(known))}"
            )
        return cls(**data)

    def summary(self) -> dict:
        """Each method's headline figures (the stage record's)."""
        keep = ("gsr", "tcr", "apc", "psr", "episodes")
        return {m: {k: v[k] for k in keep} for m, v in self.methods.items()}


def _plain(v: Any):
    """JSON for what the protocol's dicts may hold beyond plain types (numpy scalars, arrays)."""
    if hasattr(v, "tolist"):
        return v.tolist()
    raise TypeError(f"a results field holds {type(v).__name__}, which JSON cannot")
