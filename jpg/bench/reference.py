"""The PyTorch reference: run :mod:`jpg.bench.torch_reference` in a venv with torch, and our
speed-up over its figures (``*_x_torch``).

torch is not a dependency of jpg, and nothing in jpg imports it: the reference is a script
run by another python (``--torch PYTHON``), whose one JSON line this module reads. A venv
for it: ``python3 -m venv ~/.cache/jpg-torchref && ~/.cache/jpg-torchref/bin/pip install torch numpy``.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

# the project's own PyTorch reference (docs/benchmarks.md), run by --torch PYTHON in the same sitting
TORCH_SCRIPT = Path(__file__).resolve().parent / "torch_reference.py"


def run_torch_reference(python: str, script: Path = TORCH_SCRIPT, repeats: int | None = None) -> dict:
    """The PyTorch reference's JSON (``script`` run by ``python``, a venv with torch; the last
    line it prints). ``repeats``: passed on as ``--repeats`` (the reference counts its calls
    from it as the JAX benchmarks do)."""
    if not Path(script).is_file():
        raise FileNotFoundError(f"no PyTorch reference at {script}: pass --torch-script PATH")
    args = [] if repeats is None else ["--repeats", str(int(repeats))]
    proc = subprocess.run([python, str(script), *args], capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"the PyTorch reference failed (exit {proc.returncode}):\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def torch_ratios(results: dict[str, dict[str, float]], ref: dict) -> None:
    """Add the PyTorch reference's figures and our speed-up over them (``*_x_torch``, > 1:
    we are faster) to ``results``, in place, for the benches that ran.

    ``ref`` needs ``{"gsp_latency_b1": {"ms"}, "gsp_throughput_b256": {"images_per_s"}}`` for
    ``gsp`` and ``{"train_b128": {"samples_per_s"}}`` for ``ae``."""
    if "gsp" in results:
        g = results["gsp"]
        t1, t256 = ref["gsp_latency_b1"]["ms"], ref["gsp_throughput_b256"]["images_per_s"]
        g |= {"torch_one_observation_ms": t1, "torch_batch256_observations_per_s": t256}
        g["one_observation_x_torch"] = t1 / g["one_observation_ms"]
        g["one_observation_sync_x_torch"] = t1 / g["one_observation_sync_ms"]
        if "one_observation_jax_client_ms" in g:
            g["one_observation_jax_client_x_torch"] = t1 / g["one_observation_jax_client_ms"]
        g["batch256_x_torch"] = g["batch256_observations_per_s"] / t256
    if "ae" in results:
        a, t = results["ae"], ref["train_b128"]["samples_per_s"]
        a |= {"torch_train_samples_per_s": t, "train_x_torch": a["train_samples_per_s"] / t}
