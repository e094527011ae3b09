"""The layout of a run's folder (``python -m jpg.train --workdir DIR``): every path, here.

::

    recipe.json               the recipe the run was started with (checked on every rerun)
    stages/<stage>.json       what each finished stage reported; its presence marks it done
    stages/<stage>.clock.json its wall time so far, over every process that worked on it
    stages/<stage>.started.json  the recipe an unfinished stage was started with (checked on resume)
    .lock                     held by the one process working in the run (jpg.files.WorkdirLock)
    data/                     shards + manifest.json (collect; the layout is jpg.data's)
    ckpt/ae_train/            autoencoder training state, every epoch (for resuming)
    ckpt/ae/                  the trained autoencoder's parameters
    ckpt/gsp/                 the trained GSP's parameters; with ckpt/ae: jpg.load_gsp(DIR)
    gsp/latents.npz           the latents and labels of every split (for notebooks)
    gsp/latent_norm.npz       their training split's mean and std (the policies' standardisation)
    gsp/metrics.json          test-split accuracy, F1, AUC, ECE and the training history
    ckpt/sac/<policy>/        SAC state, buffer and RNG every few chunks (for resuming)
    ckpt/policy/<policy>/     the trained push policy: actor parameters, its config and the
                              latent's standardisation (jpg.policy.load)
    sac/<policy>/episodes.jsonl, summary.json   the training episodes and their summary
    eval/episodes.jsonl       every evaluation episode (the cache that makes eval resumable)
    eval/results.json         Table I per method with 95% intervals, the seeds, the sweep
    report.md                 Table I beside the paper's figures
    figures/                  gsp_accuracy.png (Fig. 3), ae_loss.png, sac_reward.png (Fig. 4),
                              filmstrip.png (Fig. 5), grasp_success_training.png (Fig. 6),
                              threshold_sweep.png

``<policy>`` is ``ours`` or ``sac_no_gsp`` (:data:`jpg.recipe.POLICIES`), followed by
``-seed<s>`` for every training seed after a recipe's first (``training_seeds``). Checkpoint
folders hold ``<step>/state.pkl`` + ``metadata.json`` (:mod:`jpg.ckpt`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path


def absolute(path: str | Path) -> Path:
    """``path`` made absolute against the current folder, once, where a run's folder is named:
    a relative path that crossed to a worker process (another current folder, another machine)
    or was stored would name another place there. ``..`` is folded; symbolic links are kept."""
    return Path(os.path.abspath(Path(path).expanduser()))


PROJECT_ROOT = Path(__file__).resolve().parents[1]  # the checkout: where train/, envs/ and runs/ are


def from_env(var: str = "JPG_WORKDIR", default: str = "runs/default") -> Path:
    """The workdir named by the environment variable ``var`` (else ``default``), for the
    notebooks. A relative path is taken from the project's root, where the README runs
    ``python -m jpg.train`` (its ``runs/<recipe name>``), not from the kernel's folder
    (``notebooks/``, under Jupyter)."""
    path = Path(os.environ.get(var) or default).expanduser()
    return absolute(path if path.is_absolute() else PROJECT_ROOT / path)


@dataclass(frozen=True)
class SACRun:
    """The files of one SAC training run: its log folder and its checkpoint folders."""

    root: Path
    ckpt: Path
    policy: Path

    def __post_init__(self):  # absolute, as a Workdir's (a worker may run in another folder)
        for name in ("root", "ckpt", "policy"):
            object.__setattr__(self, name, absolute(getattr(self, name)))

    @classmethod
    def under(cls, root: str | Path) -> SACRun:
        """A self-contained run folder: ``root/{episodes.jsonl, summary.json, ckpt/, policy/}``."""
        root = Path(root)
        return cls(root, root / "ckpt", root / "policy")

    @property
    def episodes(self) -> Path:
        return self.root / "episodes.jsonl"

    @property
    def summary(self) -> Path:
        return self.root / "summary.json"


@dataclass(frozen=True)
class Workdir:
    """Every path of a run under ``root`` (the module docstring is the layout). ``root`` is
    made absolute here (:func:`absolute`), so every path below it is too."""

    root: Path

    def __init__(self, root: str | Path):
        object.__setattr__(self, "root", absolute(root))

    # ---------------------------------------------------------------- the run
    @property
    def recipe(self) -> Path:
        return self.root / "recipe.json"

    def stage_done(self, stage: str) -> Path:
        return self.root / "stages" / f"{stage}.json"

    def stage_started(self, stage: str) -> Path:
        return self.root / "stages" / f"{stage}.started.json"

    def stage_clock(self, stage: str) -> Path:
        return self.root / "stages" / f"{stage}.clock.json"

    # ---------------------------------------------------------------- stages
    @property
    def data(self) -> Path:
        return self.root / "data"

    @property
    def ckpt(self) -> Path:
        return self.root / "ckpt"

    @property
    def ae_train(self) -> Path:
        return self.ckpt / "ae_train"

    @property
    def ae(self) -> Path:
        return self.ckpt / "ae"

    @property
    def gsp(self) -> Path:
        return self.ckpt / "gsp"

    @property
    def latents(self) -> Path:
        return self.root / "gsp" / "latents.npz"

    @property
    def latent_norm(self) -> Path:
        return self.root / "gsp" / "latent_norm.npz"

    @property
    def gsp_metrics(self) -> Path:
        return self.root / "gsp" / "metrics.json"

    @property
    def policies(self) -> Path:
        """``ckpt/policy``: every trained push policy's inference checkpoint."""
        return self.ckpt / "policy"

    def sac(self, policy: str) -> SACRun:
        return SACRun(self.root / "sac" / policy, self.ckpt / "sac" / policy, self.policies / policy)

    @property
    def eval_episodes(self) -> Path:
        return self.root / "eval" / "episodes.jsonl"

    @property
    def results(self) -> Path:
        return self.root / "eval" / "results.json"

    @property
    def report(self) -> Path:
        return self.root / "report.md"

    def figure(self, name: str) -> Path:
        """``figures/<name>.png``."""
        return self.root / "figures" / f"{name}.png"
