"""Recipes (``train/*.toml``): one section per stage, loaded into a frozen :class:`Recipe`,
and every check that spans sections, made before any work starts.

Sections: ``[run]`` (:class:`jpg.executor.RunConfig`: where the parallel stages run),
``[collect]`` (:class:`jpg.data.CollectConfig`), ``[ae]``
(:class:`jpg.autoencoder.AEConfig`), ``[gsp]`` (:class:`jpg.gsp.GSPConfig`), ``[sac]`` and
``[sac_no_gsp]`` (:class:`jpg.rollout.SACStageConfig`: our GSP-rewarded policy and the
baseline without the GSP; :data:`POLICIES` maps each policy to its section) and
``[eval]`` (:class:`EvalConfig`, kept here because its checks span the others).

:func:`check` is the one place for cross-section rules: the scene exists, the camera
image suits the autoencoder's patch layers, the splits leave a training split, the
rewards match their sections, no stage pushes more often than the scene allows, and the
scene seeds of collection, every SAC run and the evaluation are disjoint. With a
workdir, it reads the seeds each finished SAC run really used.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

from jpg.config import ConfigError, bounds, choices, from_dict, load_toml
from jpg.configs import GSP_REWARDS, REMOVED_OFF, AEConfig, CollectConfig, GSPConfig, RunConfig, SACStageConfig
from jpg.eval import cases as cases_lib
from jpg.eval import methods as methods_lib
from jpg.sim.config import load_scene, resolve_scene
from jpg.workdir import Workdir

RECIPES_DIR = Path(__file__).resolve().parents[1] / "train"
POLICIES = {"ours": "sac", "sac_no_gsp": "sac_no_gsp"}  # the trained push policies and their recipe sections
TAU_RULES = ("fixed", "max_tcr", "max_tcr_1se", "max_tcr_1se_scenes")
SEED_STRIDE = 100_000  # training seed k's SAC runs start k * SEED_STRIDE scenes after the section's first_seed


@dataclass(frozen=True)
class SACRunSpec:
    """One SAC training run: a policy trained with one training seed."""

    name: str  # its folder and its column: the policy's name, with "-seed<s>" after the first training seed
    policy: str  # a key of POLICIES
    seed: int  # the training seed: the agent's seed is its section's agent.seed plus this
    cfg: SACStageConfig  # its section, with this run's agent seed and scene seeds


@dataclass(frozen=True)
class SeedBlocks:
    """The ``[seeds]`` section: three disjoint blocks of scene seeds, ``[first, last]`` each.

    ``train``: collection and every SAC run; ``validation``: the scenes every choice is
    made on (tau, sweeps, comparisons); ``test``: the scenes Table I is reported on, run
    once with the chosen settings.
    """

    train: tuple[int, int] = (1_000_000, 2_999_999)
    validation: tuple[int, int] = (4_000_000, 4_999_999)
    test: tuple[int, int] = (3_000_100, 3_999_999)  # 3,000,000-3,000,099 informed earlier choices

    def _check(self) -> str | None:
        blocks = {"train": self.train, "validation": self.validation, "test": self.test}
        for name, (lo, hi) in blocks.items():
            if not 0 <= lo <= hi:
                return f"'{name}' must be [first, last] with 0 <= first <= last, got [{lo}, {hi}]"
        items = sorted(blocks.items(), key=lambda kv: kv[1][0])
        for (a, (_, hi_a)), (b, (lo_b, _)) in zip(items, items[1:]):
            if lo_b <= hi_a:
                return f"the blocks '{a}' {list(blocks[a])} and '{b}' {list(blocks[b])} overlap"
        return None

    def as_dict(self) -> dict:
        return {"train": list(self.train), "validation": list(self.validation), "test": list(self.test)}


@dataclass(frozen=True)
class EvalConfig:
    """The ``[eval]`` section of a recipe (:mod:`jpg.evaluate`).

    Tau is chosen on ``validation_scenes`` scenes of the validation block by ``tau_rule``:
    ``fixed`` keeps ``tau_threshold``; ``max_tcr`` takes the tau of ``sweep_taus`` (and
    ``tau_threshold``) with the highest task completion on them, ties going to fewer
    pushes, then to the lower tau; ``max_tcr_1se`` the fewest pushes among the taus within
    one standard error of that highest TCR, the error over the pooled episodes (scenes times
    training seeds: narrower for a trained method than for the others);
    ``max_tcr_1se_scenes`` the same with the error over the validation scenes, the same for
    every method whatever its training seeds: the one rule that treats every method alike
    (:func:`jpg.eval.protocol.choose_tau`). Table I then runs once on ``num_scenes`` test
    scenes.

    ``max_pushes`` is the push count of the baselines that do not stop (``heuristic``,
    ``sac_no_gsp``: the paper's five); ``gated_max_pushes`` is the budget of the methods that
    push only while P < tau (``gated`` in :mod:`jpg.eval.methods`), unset: ``max_pushes``
    (:meth:`pushes`). ``methods``: Table I's columns, registered methods (checked when the
    recipe is loaded, so a plugin's method needs its plugin loaded first). ``budgets``: the
    gated methods again at these push budgets, each at its own tau, on the validation
    scenes (results.json's ``budgets``). ``case_variants``: how many variants of each
    hand-built case in ``cases`` (default: all of :data:`jpg.eval.cases.CASES`) every method
    plays (results.json's ``cases``; 0: none), variants ``case_first_variant`` onward
    (:meth:`case_variant_ids`: another first variant gives other layouts of the same cases,
    for a table whose cases no earlier table played). ``retry_actions``: the budget
    of the retry protocol's table (``retry``; 0: none): after a missed grasp the episode
    goes on, pushes and grasps both counted, until the target is lifted or that many
    actions are spent (:meth:`jpg.eval.episodes.Worker.episode`). ``look``: see
    :mod:`jpg.eval.ledger` (every look at the test scenes is a line of the test ledger).
    """

    num_scenes: int = field(default=200, metadata=bounds(1, 1_000_000))  # test scenes: the block's first
    validation_scenes: int = field(default=100, metadata=bounds(0, 1_000_000))  # the validation block's first
    tau_threshold: float = field(default=0.5, metadata=bounds(0.0, 1.01))
    tau_rule: str = field(default="max_tcr", metadata=choices(*TAU_RULES))
    max_pushes: int = field(default=5, metadata=bounds(0, 50))  # at most the scene's max_pushes (checked)
    gated_max_pushes: int | None = field(default=None, metadata=bounds(0, 50))  # the gated methods' budget
    methods: tuple[str, ...] = methods_lib.TABLE_I
    sweep_taus: tuple[float, ...] = field(default=(0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9), metadata=bounds(0.0, 1.01))
    heuristic_below_top_m: float = field(default=0.01, metadata=bounds(0.0, 0.1))
    budgets: tuple[int, ...] = field(default=(), metadata=bounds(1, 50))  # other gated budgets, on validation
    case_variants: int = field(default=12, metadata=bounds(0, 1000))  # per hand-built case (jpg.eval.cases)
    case_first_variant: int = field(default=0, metadata=bounds(0, 1_000_000))  # the variants' first index
    cases: tuple[str, ...] = cases_lib.CASES  # which hand-built cases are played (jpg.eval.cases.CASES)
    retry_actions: int = field(default=10, metadata=bounds(0, 50))  # the retry protocol's budget (0: no table)
    # what the look at the test scenes is, where the ledger cannot find it (jpg.eval.ledger.GIVEN):
    # "auto" finds it; "regression check" declares other models' look at used test scenes
    look: str = field(default="auto", metadata=choices("auto", "regression check"))

    def _check(self) -> str | None:
        # whether each name is registered is checked where the methods are used, after any
        # plugin has registered its own (check_methods): loading a recipe needs no registry
        bad = [m for m in self.methods if not (isinstance(m, str) and m.isidentifier())]
        if bad:
            return f"'methods' names {', '.join(map(repr, bad))}: a method's name is an identifier"
        if len(set(self.methods)) != len(self.methods):
            return f"'methods' lists a method twice: {list(self.methods)}"
        unknown = [c for c in self.cases if c not in cases_lib.CASES]
        if unknown:
            return f"'cases' names {', '.join(map(repr, unknown))}: expected some of {', '.join(cases_lib.CASES)}"
        if len(set(self.cases)) != len(self.cases):
            return f"'cases' lists a case twice: {list(self.cases)}"
        return None

    def case_variant_ids(self) -> range:
        """The variant indices every hand-built case is played on (:func:`jpg.eval.cases.scene`)."""
        return range(self.case_first_variant, self.case_first_variant + self.case_variants)

    def pushes(self, method: str) -> int:
        """The most pushes an episode of ``method`` may make."""
        gated = methods_lib.get(method).gated and self.gated_max_pushes is not None
        return self.gated_max_pushes if gated else self.max_pushes


def check_methods(recipe: Recipe) -> None:
    """Every method of ``eval.methods`` is registered (after the plugins have loaded)."""
    unknown = [m for m in recipe.eval.methods if m not in methods_lib.names()]
    if unknown:
        raise ConfigError(
            f"eval.methods names {', '.join(map(repr, unknown))}; expected registered methods: "
            f"{', '.join(methods_lib.names())} (jpg.eval.methods; a plugin's method needs --plugin FILE)"
        )


@dataclass(frozen=True)
class Recipe:
    """A training recipe (``train/*.toml``): one section per stage."""

    name: str = "default"
    # SAC runs per policy, one per training seed: the first keeps the section's first_seed,
    # the k-th starts k * SEED_STRIDE scenes later (the autoencoder and GSP are trained once)
    training_seeds: tuple[int, ...] = field(default=(0,), metadata=bounds(0, 2**31 - 1))
    run: RunConfig = field(default_factory=RunConfig)
    seeds: SeedBlocks = field(default_factory=SeedBlocks)
    collect: CollectConfig = field(default_factory=CollectConfig)
    ae: AEConfig = field(default_factory=AEConfig)
    gsp: GSPConfig = field(default_factory=GSPConfig)
    sac: SACStageConfig = field(default_factory=SACStageConfig)
    sac_no_gsp: SACStageConfig = field(
        default_factory=lambda: SACStageConfig(reward="latent", first_seed=2_500_000, tau_threshold=1.01)
    )
    eval: EvalConfig = field(default_factory=EvalConfig)

    def policy(self, name: str) -> SACStageConfig:
        """The SAC section that trains policy ``name`` (a key of :data:`POLICIES`)."""
        return getattr(self, POLICIES[name])

    def sac_runs(self, policy: str | None = None) -> list[SACRunSpec]:
        """Every SAC run (or those of one policy): one per policy and training seed."""
        out = []
        for p in POLICIES if policy is None else (policy,):
            section = self.policy(p)
            for k, seed in enumerate(self.training_seeds):
                agent = replace(section.agent, seed=section.agent.seed + seed)  # [0] keeps the section's seed
                cfg = replace(section, first_seed=section.first_seed + k * SEED_STRIDE, agent=agent)
                out.append(SACRunSpec(p if k == 0 else f"{p}-seed{seed}", p, seed, cfg))
        return out

    def test_seeds(self) -> list[int]:
        """The scenes of Table I: the test block's first ``eval.num_scenes``."""
        return list(range(self.seeds.test[0], self.seeds.test[0] + self.eval.num_scenes))

    def validation_seeds(self) -> list[int]:
        """The scenes every choice is made on: the validation block's first ``eval.validation_scenes``."""
        return list(range(self.seeds.validation[0], self.seeds.validation[0] + self.eval.validation_scenes))


# Options removed from the code on 2026-12-17 (measured, not adopted: docs/results/; their code
# is in commit cd9d882), with the values that left them off. A recipe that a run stored
# (recipe.json, a stage record) with them off still loads; one that used them is refused.
REMOVED = {"sac": REMOVED_OFF, "sac_no_gsp": REMOVED_OFF, "eval": {"critic_candidates": any, "contact_candidates": any}}


def from_stored(raw: dict, source: str | None = None) -> Recipe:
    """A recipe as a run stored it (``recipe.json``, a stage's record), written by this code
    or by code before an option was removed (:data:`REMOVED`)."""
    raw = {k: dict(v) if isinstance(v, dict) else v for k, v in raw.items()}
    for section, options in REMOVED.items():
        part = raw.get(section)
        if not isinstance(part, dict):
            continue
        for key, off in options.items():
            if key not in part:
                continue
            value = part.pop(key)
            if off is not any and value != off:
                raise ConfigError(
                    f"{source + ': ' if source else ''}the run used '{section}.{key}' = {value!r}, an option removed "
                    "on 2026-12-17 (not adopted; docs/results/); its code is in commit cd9d882"
                )
    return from_dict(Recipe, raw, source=source)


def load_recipe(path: str | Path) -> Recipe:
    """Load a recipe (a path, or one relative to the project's root) and :func:`check` it."""
    path = Path(path)
    if not path.is_file() and (RECIPES_DIR.parent / path).is_file():
        path = RECIPES_DIR.parent / path
    recipe = load_toml(Recipe, path)
    check_name(recipe, source=str(path))
    check(recipe, source=str(path))
    return recipe


def check_name(recipe: Recipe, source: str | None = None) -> None:
    """A recipe file's ``name`` is a plain name: it names the default workdir ``runs/<name>``
    (``"../../elsewhere"`` would write outside ``runs/``). Recipes made in code with an
    explicit workdir (``jpg.ablation``'s variants) are not held to it."""
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,99}", recipe.name) or ".." in recipe.name:
        raise ConfigError(
            f"{source + ': ' if source else ''}'name' is {recipe.name!r}; expected a plain name (letters, digits, "
            "'_', '-', '.'; no '..' or '/'): it names the default workdir runs/<name>"
        )


def check(recipe: Recipe, workdir: str | Path | None = None, source: str | None = None) -> None:
    """Every cross-section rule; a :class:`~jpg.config.ConfigError` names the first broken one."""
    where = f"{source}: " if source else ""
    scene_path = resolve_scene(recipe.collect.scene)
    if not Path(scene_path).is_file():
        raise ConfigError(f"{where}'collect.scene' names {recipe.collect.scene}, which does not exist")
    scene = load_scene(scene_path)
    cam = scene.camera
    n = len(recipe.ae.channels)
    if cam.width % (1 << n) or cam.height % (1 << n):
        raise ConfigError(
            f"{where}'ae.channels' has {n} patch layers, so the camera image ({cam.width} x {cam.height}) "
            f"must be divisible by {1 << n}"
        )
    c = recipe.collect
    if len(set(recipe.training_seeds)) != len(recipe.training_seeds) or not recipe.training_seeds:
        raise ConfigError(f"{where}'training_seeds' must list distinct seeds, got {list(recipe.training_seeds)}")
    if c.policy_share > 0 and not c.policy_run:
        raise ConfigError(
            f"{where}'collect.policy_share' is {c.policy_share}, but 'collect.policy_run' is empty; expected the "
            "workdir of a finished python -m jpg.train run whose policy pushes (or policy_share = 0)"
        )
    if c.policy_share > 0 and workdir is not None and Path(c.policy_run).resolve() == Path(workdir).resolve():
        raise ConfigError(f"{where}'collect.policy_run' is this run's own workdir ({workdir}); expected an earlier run")
    if c.val_percent + c.test_percent >= 100:
        raise ConfigError(f"{where}'collect.val_percent' + 'collect.test_percent' must leave a training split")
    if recipe.sac.reward not in GSP_REWARDS:
        raise ConfigError(
            f"{where}'sac.reward' must be one of {', '.join(GSP_REWARDS)} (ours, rewarded by the GSP); "
            f"got {recipe.sac.reward!r}; the baseline without it is [sac_no_gsp]"
        )
    if recipe.sac_no_gsp.reward != "latent":
        raise ConfigError(f"{where}'sac_no_gsp.reward' must be 'latent' (the SAC baseline without the GSP)")
    for key, value in (
        ("collect.max_pushes", c.max_pushes),
        ("sac.max_pushes", recipe.sac.max_pushes),
        ("sac_no_gsp.max_pushes", recipe.sac_no_gsp.max_pushes),
        ("eval.max_pushes", recipe.eval.max_pushes),
    ):
        if value > scene.max_pushes:
            raise ConfigError(
                f"{where}'{key}' is {value}, but the scene ({recipe.collect.scene}) refuses a push after "
                f"max_pushes = {scene.max_pushes}; expected at most {scene.max_pushes}"
            )
    check_seeds(recipe, workdir, source)


def seed_ranges(recipe: Recipe, workdir: str | Path | None = None, require_sac: bool = False) -> dict:
    """``{what: (block, [first, end))}``: the scene seeds each stage uses and the block they
    must lie in.

    A SAC run uses as many scenes as it needs; before it has run only its first seed is
    known; with a workdir, the range it really used (its summary). ``require_sac``: a SAC
    run without a summary is an error (the evaluation needs every record).
    """
    c = recipe.collect
    test, val = recipe.test_seeds(), recipe.validation_seeds()
    ranges = {
        "collect": ("train", (c.first_seed, c.first_seed + c.num_attempts)),
        "eval (test scenes)": ("test", (test[0], test[-1] + 1)),
    }
    if val:
        ranges["eval (validation scenes)"] = ("validation", (val[0], val[-1] + 1))
    for run in recipe.sac_runs():
        s = run.cfg.first_seed
        span = (s, s + 1)
        if workdir is not None:
            summary = Workdir(workdir).sac(run.name).summary
            if summary.is_file():
                got = json.loads(summary.read_text())
                span = (int(got["first_seed"]), int(got["next_seed"]))
            elif require_sac:
                raise ConfigError(f"{summary} is missing: the seeds the SAC run '{run.name}' used are unknown")
        ranges[f"sac ({run.name})"] = ("train", span)
    return ranges


def check_seeds(
    recipe: Recipe, workdir: str | Path | None = None, source: str | None = None, require_sac: bool = False
) -> None:
    """Refuse a recipe whose stages use seeds outside their block (:class:`SeedBlocks`) or
    each other's seeds (:func:`seed_ranges`), naming both."""
    where = f"{source}: " if source else ""
    blocks = recipe.seeds.as_dict()
    ranges = seed_ranges(recipe, workdir, require_sac)
    for what, (block, (lo, hi)) in ranges.items():
        first, last = blocks[block]
        if lo < first or hi - 1 > last:
            raise ConfigError(
                f"{where}the scene seeds of '{what}' [{lo}, {hi}) leave the {block} block [{first}, {last}] "
                "([seeds] in the recipe)"
            )
    items = sorted(((k, span) for k, (_, span) in ranges.items()), key=lambda kv: kv[1][0])
    for i, (a, (lo_a, hi_a)) in enumerate(items):
        for b, (lo_b, hi_b) in items[i + 1 :]:
            if lo_b < hi_a and lo_a < hi_b:
                raise ConfigError(
                    f"{where}the scene seeds of '{b}' [{lo_b}, {hi_b}) overlap the {a} stage's seeds "
                    f"[{lo_a}, {hi_a}); move one of their first_seed"
                )
