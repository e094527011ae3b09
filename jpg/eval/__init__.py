"""The evaluation: Table I, tau on validation scenes, comparisons (paper IV).

* :mod:`jpg.eval.methods`: the registry, the one module that says how each method behaves
  (whether it stops once P >= tau, which trained policy it acts with, where it pushes,
  which settings its cached episodes depend on). A new method is one :func:`register` call,
  in ``jpg/`` or in a plugin outside it (``experiments/``).
* :mod:`jpg.eval.episodes`: one episode loop that knows no method names, the workers and
  the episode cache.
* :mod:`jpg.eval.stats`: the metrics of a set of episodes, Wilson and bootstrap intervals,
  the exact McNemar test, paired differences.
* :mod:`jpg.eval.protocol`: the tau rules, the validation sweep, the per-seed tables, Table I
  (:func:`jpg.eval.protocol.evaluate`) and the comparisons on validation scenes.
* :mod:`jpg.eval.report`: the tables, figures and ``report.md``.
* :mod:`jpg.eval.cli`: ``python -m jpg.evaluate``.

This package's ``__init__`` imports nothing, so that :mod:`jpg.recipe` can consult the
registry without importing the protocol (which imports the recipe).
"""
