"""``python -m jpg.evaluate``: compare methods of a trained run on its validation scenes,
or sweep tau (:mod:`jpg.eval.cli`). The evaluation itself is the package :mod:`jpg.eval`."""

from jpg.eval.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
