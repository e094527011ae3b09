"""The methods of Table I: a registry, the one place that says how each method behaves.

A :class:`Method` says

* whether it is ``gated``: it pushes only while P < tau (and at most the gated budget,
  ``eval.gated_max_pushes``), then grasps; an ungated method pushes ``eval.max_pushes``
  times (``pushes=False``: not at all) and grasps;
* which trained ``policy`` it acts with (a key of :data:`jpg.recipe.POLICIES`), if any: a
  method with a policy has one run per training seed, the others one run for all;
* how it picks a push point: ``start(ctx)`` is called at the start of each episode with a
  :class:`Context` (the scene seed, the SAC run, the eval settings, the scene's public
  geometry, the trained policies, a per-worker cache) and returns a :data:`Pusher`,
  ``(obs, info, z, p) -> (point, extras)``, where ``extras`` is a dict of what the method
  wants recorded for that push (each key becomes a list under the episode record's
  ``extras``, so no extra can change a metric; empty: nothing);
* whether it is ``privileged``: it reads simulator state beyond the observation and info
  (``ctx.sim``, the env, is given to such a method only), and the report marks it;
* which ``settings`` its cached episodes depend on, besides the scene, tau, the budget and
  the trained models (``settings(eval_config) -> dict``; each is written into the record
  and compared before a cached episode is reused).

:func:`register` adds a method; the order of registration is the order of a table's
columns. A plugin outside the package registers its own (``experiments/`` holds one)
and is loaded with :func:`load_plugin` (``python -m jpg.evaluate --plugin PATH``); the
workers that run its episodes load it too.

The built-in methods (each episode starts from ``env.reset(seed=s)``, the same seeds for
every method):

* ``ours``: gated; pushes at the SAC policy's mean action.
* ``heuristic_gsp``, ``random_gsp``: gated exactly like ours; push at the height heuristic's
  point, or a uniform random one. Ours against them tells the learnt push point from the gate.
* ``sac_no_gsp_gated``: the SAC trained without the predictor, stopping as ours does: ours
  against it tells the GSP-shaped reward (the paper's second contribution) from the gate.
* ``heuristic``: the paper's height baseline: the highest point of the depth image inside
  the push box around the target (the target's own pixels excluded), ``eval.max_pushes``
  pushes (the paper's five), then grasp.
* ``sac_no_gsp``: the SAC trained without the predictor (latent-change + grasp reward),
  mean action, ``eval.max_pushes`` pushes, then grasp.
* ``direct``: grasp at once.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import sys
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from jpg.heuristic import heuristic_point

if TYPE_CHECKING:  # only for annotations: this module is imported by jpg.recipe
    from jpg.recipe import EvalConfig

Pusher = Callable[[dict, dict, Any, float], tuple[np.ndarray, dict]]  # (obs, info, z, p) -> (point, extras)


class SealedSim:
    """``ctx.sim`` of a method that did not declare ``privileged=True``: any use says so."""

    def __init__(self, method: str):
        self._method = method

    def __getattr__(self, name: str):
        raise PermissionError(
            f"method {self._method!r} read the simulator (ctx.sim.{name}): a method that reads simulator state "
            "beyond the observation declares it, Method(..., privileged=True), and the report marks it"
        )


@dataclass(frozen=True)
class Context:
    """What a method's ``start`` is given at the start of each episode: all it may use.

    ``seed``: the scene's seed (a hand-built case's variant); ``sac_run``: the SAC run it
    acts with (None without a policy); ``eval``: the recipe's eval settings; ``scene``: the
    scene's public configuration (``jpg.sim.config.SceneConfig``: the push box, camera and
    tray, what :func:`jpg.heuristic.heuristic_point` reads); ``greedy(sac_run)``: the run's
    jitted mean action, ``(z, p, mask, depth) -> point`` (``depth``, the observation's, is read
    by a policy that sees the push box's heights); ``policy(sac_run)``: ``(Policy, actor)``
    (:func:`jpg.policy.load`); ``cached(key, make)``: ``make()`` made once per worker (a
    method's jitted functions); ``sim``: the env, for a method registered with
    ``privileged=True`` only (anything else that touches it gets a ``PermissionError``).
    """

    seed: int
    sac_run: str | None
    eval: EvalConfig
    scene: Any
    greedy: Callable[[str], Callable]
    policy: Callable[[str], tuple]
    cached: Callable[[Any, Callable[[], Any]], Any]
    sim: Any = None


def _no_settings(cfg: EvalConfig) -> dict:
    return {}


@dataclass(frozen=True)
class Method:
    """How one method of the evaluation behaves (see the module docstring)."""

    name: str
    start: Callable[[Context], Pusher]  # called once per episode
    gated: bool = False  # pushes only while P < tau
    policy: str | None = None  # the trained policy it acts with (a key of jpg.recipe.POLICIES)
    pushes: bool = True  # False: grasps at once
    settings: Callable[[EvalConfig], dict] = _no_settings
    privileged: bool = False  # reads simulator state beyond the observation (ctx.sim); the report marks it
    doc: str = ""  # one line for tables and --help
    plugin: str | None = field(default=None, compare=False)  # the plugin that registered it (None: jpg)


_REGISTRY: dict[str, Method] = {}
_PLUGINS: list[str] = []  # load_plugin's arguments, in order, for the workers


def register(method: Method, replace: bool = False) -> Method:
    """Add ``method`` to the registry (``replace``: over one of the same name)."""
    if not method.name.isidentifier():
        raise ValueError(f"a method's name is an identifier (it names columns and cache keys), got {method.name!r}")
    if method.name in _REGISTRY and not replace and _REGISTRY[method.name] != method:
        raise ValueError(f"a method named {method.name!r} is registered already; pass replace=True to replace it")
    _REGISTRY[method.name] = method
    return method


def get(name: str) -> Method:
    """The registered method ``name``; an unknown name is a ``KeyError`` that lists the known ones."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(
            f"unknown method {name!r}; expected one of {', '.join(_REGISTRY)} (a plugin's method needs --plugin)"
        ) from None


def names() -> tuple[str, ...]:
    """Every registered method, in table order."""
    return tuple(_REGISTRY)


def plugins() -> tuple[str, ...]:
    """The plugins loaded so far (what a worker must load to run their methods)."""
    return tuple(_PLUGINS)


def load_plugin(spec: str) -> None:
    """Import a plugin that registers methods: a ``.py`` file, or a module name on the path.
    Loading one twice does nothing."""
    if spec in _PLUGINS:
        return
    before = set(_REGISTRY)
    if spec.endswith(".py"):
        path = Path(spec).resolve()
        if not path.is_file():
            raise FileNotFoundError(f"plugin {spec} does not exist")
        name = f"jpg_plugin_{path.stem}"
        module_spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(module_spec)
        sys.modules[name] = module
        module_spec.loader.exec_module(module)
        spec = str(path)
    else:
        importlib.import_module(spec)
    for name in set(_REGISTRY) - before:  # what this plugin registered: its episodes carry its source's hash
        _REGISTRY[name] = replace(_REGISTRY[name], plugin=spec)
    if spec not in _PLUGINS:
        _PLUGINS.append(spec)


def plugin_sha256(spec: str) -> str:
    """The sha256 of a plugin's source file (a ``.py`` path, or a module's file)."""
    if spec.endswith(".py"):
        path = Path(spec)
    else:
        found = importlib.util.find_spec(spec)
        if found is None or not found.origin:
            raise FileNotFoundError(f"plugin module {spec} has no source file")
        path = Path(found.origin)
    return hashlib.sha256(path.read_bytes()).hexdigest()


# ------------------------------------------------------------------ the built-in methods
def _heuristic_settings(cfg: EvalConfig) -> dict:
    return {"heuristic_below_top_m": cfg.heuristic_below_top_m}


def _policy_mean(ctx: Context) -> Pusher:
    greedy = ctx.greedy(ctx.sac_run)
    return lambda obs, info, z, p: (greedy(z, p, obs["mask"], obs["depth"]), {})


def _heuristic(ctx: Context) -> Pusher:
    below, scene = ctx.eval.heuristic_below_top_m, ctx.scene
    return lambda obs, info, z, p: (heuristic_point(obs, info, scene, below), {})


def _random(ctx: Context) -> Pusher:
    rng = np.random.default_rng([ctx.seed, 11])  # the same points for a scene, whatever runs it
    return lambda obs, info, z, p: (rng.uniform(-1.0, 1.0, 3).astype(np.float32), {})


def _never(ctx: Context) -> Pusher:
    def push(obs, info, z, p):
        raise RuntimeError("direct does not push")

    return push


register(Method("ours", _policy_mean, gated=True, policy="ours", doc="the SAC policy's mean action, gated"))
register(
    Method(
        "heuristic_gsp",
        _heuristic,
        gated=True,
        settings=_heuristic_settings,
        doc="the height heuristic's point, gated like ours",
    )
)
register(Method("random_gsp", _random, gated=True, doc="a uniform random point, gated like ours"))
register(
    Method(
        "sac_no_gsp_gated",
        _policy_mean,
        gated=True,
        policy="sac_no_gsp",
        doc="the SAC trained without the GSP, stopping as ours does: the GSP-shaped reward apart from the gate",
    )
)
register(Method("heuristic", _heuristic, settings=_heuristic_settings, doc="the height heuristic's point, every push"))
register(Method("sac_no_gsp", _policy_mean, policy="sac_no_gsp", doc="the SAC trained without the GSP, every push"))
register(Method("direct", _never, pushes=False, doc="grasp at once"))
TABLE_I = names()  # the default columns of Table I (eval.methods)
# The method the protocol is built around: its tau is the table's (tau_per_method's others are
# each method's own), every paired entry compares it with another, and the filmstrip shows it.
REFERENCE = "ours"
