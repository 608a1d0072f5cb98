"""The verification paths pass on another machine: emulated here, since CI runs on one CPU.

Another CPU rounds differently because its matrix products and SIMD loops sum in another order.
The child process below perturbs every one of those orders the way such a machine would:

- ``CARRL_BATCH_ROWS=37``: sweeps step at most 37 episodes together and the diagnosis takes 37
  states per gradient pass, so every matrix product has other shapes (another blocking, another
  kernel, another summation order; ``carrl.io.batch_rows``);
- ``ATEN_CPU_CAPABILITY=default``: torch's elementwise and reduction kernels without SIMD;
- ``MKL_ENABLE_INSTRUCTIONS=AVX2``: MKL's matrix products (torch's BLAS) on the AVX2 code path,
  as on a machine without AVX-512;
- ``NPY_DISABLE_CPU_FEATURES``: numpy's loops without this CPU's best SIMD extensions;
- ``NUMBA_CPU_NAME=generic``: the compiled bound kernel (``carrl.certify.fused``) built for the
  baseline x86-64 CPU, whose narrower SIMD lanes and missing fused multiply-add sum and round in
  another order.

``OPENBLAS_CORETYPE`` and ``OPENBLAS_L2_SIZE`` are left alone (some machines need their own).
In the child, the shipped CartPole study is replayed with its diagnosis, the CartPole card is
recomputed and a part of the shipped highway rows is verified. The test checks that the
arithmetic did change (some float32 value differs by more than the old rule's ``1e-9``
relative, so that rule would fail here) and that ``carrl.experiments.compare``'s rule passes.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from numpy._core import _multiarray_umath as numpy_umath  # private: which SIMD numpy runs

from carrl import models
from carrl.experiments.results import verify_results
from carrl.experiments.sweep import sweep
from carrl.study.results import load_study, replay
from carrl.training import cards

OLD_RTOL = 1e-9  # the rule the shipped study results were checked with before (same CPU only)


def numpy_simd_to_disable() -> str:
    """This CPU's numpy dispatch targets above the lowest one it runs (or that one alone).

    On an AVX-512 machine: the AVX-512 groups, leaving AVX2 (the other machine of the report
    that found the problem); on an AVX2 machine: AVX2, leaving the baseline.
    """
    enabled = [t for t in numpy_umath.__cpu_dispatch__ if numpy_umath.__cpu_features__.get(t)]
    return " ".join(enabled[1:] if len(enabled) > 1 else enabled)


def other_machine_env() -> dict[str, str]:
    """The environment of the emulated machine (module docstring)."""
    env = dict(os.environ)
    env.update({"CARRL_BATCH_ROWS": "37", "ATEN_CPU_CAPABILITY": "default",
                "MKL_ENABLE_INSTRUCTIONS": "AVX2", "NPY_DISABLE_CPU_FEATURES":
                numpy_simd_to_disable(), "NUMBA_CPU_NAME": "generic", "PYTHONHASHSEED": "0"})
    return env


def _child() -> None:
    """Run the verification paths; print each comparison's summary as JSON."""
    study = load_study()
    report = replay(study, [study.selected_seed], eval_seeds=(0,), episodes=10, diagnosis=True)
    card = json.loads(models.shipped("cartpole").files().card.read_text())
    evaluation = card["evaluation"]
    config = cards.card_config("cartpole", models.shipped("cartpole").files().model,
                               evaluation["seeds"], evaluation["episodes_per_seed"])
    card_check = cards.verify_card(card, sweep(config, cache=False, progress=False))
    highway = verify_results("highway", episodes=1, seeds=(0,), kinds=("pgd",))
    print(json.dumps({
        "study": report.to_dict(orient="records"),
        "card": card_check.summary(),
        "highway": highway.comparison.summary(),
    }))


@pytest.mark.slow
def test_verification_passes_on_an_emulated_other_machine() -> None:
    out = subprocess.run([sys.executable, str(Path(__file__).resolve()), "child"],
                         env=other_machine_env(), capture_output=True, text=True, timeout=1500)
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    # the arithmetic changed: float32 numbers of the replay (its diagnosis included) moved by
    # more than the old rule allowed, and the rule passes: nothing mismatched, every value compared
    (study,) = result["study"]
    assert study["diagnosis"] and study["max_rel_diff"] > OLD_RTOL, study
    assert study["differ"] == 0 and study["episodes"] > 0 and study["values"] > 0
    for name in ("card", "highway"):
        assert result[name]["mismatches"] == 0 and result[name]["values"] > 0, result[name]
    assert np.isfinite(result["highway"]["max_rel_diff"])


def test_the_emulated_machine_disables_a_simd_level_this_cpu_has() -> None:
    disabled = numpy_simd_to_disable().split()
    assert disabled, "numpy dispatches to no SIMD target on this CPU"
    env = other_machine_env()
    assert env["CARRL_BATCH_ROWS"] == "37" and "OPENBLAS_CORETYPE" not in {
        k for k in env if k not in os.environ}


if __name__ == "__main__" and sys.argv[1:] == ["child"]:
    _child()
