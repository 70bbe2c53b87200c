"""Settings for the whole test session, applied before JAX starts.

* XLA compiles with its cheapest CPU backend passes and without the CPU fusion emitters: the
  tests run tiny batches, so compilation, not execution, is their cost (a batched env step
  compiles in about half the time). Production runs never see these flags; numbers agree with
  the default build to float rounding. An XLA flag this jaxlib does not know aborts the
  process, so a child process tries the flags first and the tests fall back to fewer.
* One persistent compilation cache (in the system temp folder, about 45 MB) for the session,
  its pytest-xdist workers and the subprocesses the tests start (they inherit the environment),
  so a program compiled once is loaded, not recompiled, wherever it recurs; a later session
  loads what is unchanged.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile

FAST_COMPILE_XLA_FLAGS = (
    "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true",
    "--xla_cpu_use_fusion_emitters=false",
)
_MARK = "--xla_backend_optimization_level=0"


def _xla_accepts(flags: str) -> bool:
    probe = [sys.executable, "-c", "import jax; jax.devices()"]
    env = {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"}
    return subprocess.run(probe, env=env, capture_output=True, timeout=300).returncode == 0


if _MARK not in os.environ.get("XLA_FLAGS", ""):  # workers and subprocesses inherit the flags
    given = os.environ.get("XLA_FLAGS", "")
    for n in range(len(FAST_COMPILE_XLA_FLAGS), 0, -1):
        flags = f"{given} {' '.join(FAST_COMPILE_XLA_FLAGS[:n])}".strip()
        if _xla_accepts(flags):
            os.environ["XLA_FLAGS"] = flags
            break
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "faultquad-tests-jax-cache")
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
