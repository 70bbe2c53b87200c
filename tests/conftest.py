"""Settings for the whole test session, applied before JAX starts.

* XLA compiles with its cheapest CPU backend passes: the tests run tiny batches, so compilation,
  not execution, is their cost (a tiny training iteration compiles in about 2/3 of the time).
  Production runs never see these flags; numbers agree with the default build to float rounding.
* One persistent compilation cache (in the system temp folder, about 45 MB) for the session,
  its pytest-xdist workers and the subprocesses the tests start (they inherit the environment),
  so a program compiled once is loaded, not recompiled, wherever it recurs; a later session
  loads what is unchanged.
"""

from __future__ import annotations

import os
import tempfile

FAST_COMPILE_XLA_FLAGS = (
    "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
)

if FAST_COMPILE_XLA_FLAGS not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {FAST_COMPILE_XLA_FLAGS}".strip()
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "faultquad-tests-jax-cache")
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
