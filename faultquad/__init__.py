"""faultquad: fault-tolerant quadruped locomotion with residual meta-RL on MuJoCo MJX.

The public API (imported on first use, so ``import faultquad`` stays light): the env
(:func:`make_env`, :class:`EnvConfig`, :func:`parse_fault`), training (:class:`TrainConfig`,
:class:`AgentConfig`, :func:`train_run`), evaluation (:func:`evaluate_sources`,
:func:`load_source`) and the deployment runtime (:class:`Policy`, :class:`Controller`).
The command lines are ``python -m faultquad.train | evaluate | export | play``.
"""

from __future__ import annotations

import builtins
import importlib
import importlib.abc
import importlib.machinery
import logging
import sys
from typing import Any

__version__ = "0.1.0"

# public name -> (module, attribute); resolved by __getattr__ on first use
_PUBLIC = {
    "EnvConfig": ("faultquad.envs.env", "EnvConfig"),
    "FaultQuadEnv": ("faultquad.envs.env", "FaultQuadEnv"),
    "make_env": ("faultquad.envs.env", "make_env"),
    "Fault": ("faultquad.envs.faults", "Fault"),
    "parse_fault": ("faultquad.envs.faults", "parse_fault"),
    "parse_fault_set": ("faultquad.envs.faults", "parse_fault_set"),
    "TrainConfig": ("faultquad.agents.pearl.train", "TrainConfig"),
    "AgentConfig": ("faultquad.agents.pearl.losses", "AgentConfig"),
    "train_run": ("faultquad.agents.pearl.train", "train"),
    "evaluate_sources": ("faultquad.evaluate", "evaluate"),
    "load_source": ("faultquad.eval.sources", "load_source"),
    "Policy": ("faultquad.export.inference", "Policy"),
    "Controller": ("faultquad.export.inference", "Controller"),
}
__all__ = ["__version__", *_PUBLIC]


def __getattr__(name: str) -> Any:
    if name in _PUBLIC:
        module, attr = _PUBLIC[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'faultquad' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_PUBLIC))


# mujoco-mjx's optional Warp backend (``mujoco.mjx.warp``) `print`s "Failed to import warp: ..."
# and "Failed to import mujoco_warp: ..." when Warp is not installed, which is the normal case
# here (we use the JAX implementation). The finder below gives that one module a `print` that
# drops exactly these two messages (logged at DEBUG on ``faultquad``) and passes everything
# else through; jax is not imported for it, nor is any other output or warning touched.
_WARP_MODULE = "mujoco.mjx.warp"
_WARP_MESSAGES = ("Failed to import warp:", "Failed to import mujoco_warp:")


def _warp_print(*args: Any, **kwargs: Any) -> None:
    if args and isinstance(args[0], str) and args[0].startswith(_WARP_MESSAGES):
        logging.getLogger(__name__).debug("mujoco.mjx: %s", " ".join(map(str, args)))
        return
    builtins.print(*args, **kwargs)


class _QuietWarpLoader(importlib.abc.Loader):
    """Delegates to the real loader; the module runs with :func:`_warp_print` as `print`."""

    def __init__(self, loader: Any) -> None:
        self._loader = loader

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> Any:
        return self._loader.create_module(spec)

    def exec_module(self, module: Any) -> None:
        module.__dict__["print"] = _warp_print
        try:
            self._loader.exec_module(module)
        finally:
            if module.__dict__.get("print") is _warp_print:
                del module.__dict__["print"]

    def __getattr__(self, name: str) -> Any:  # get_resource_reader, is_package, ...
        return getattr(self._loader, name)


class _QuietWarpFinder(importlib.abc.MetaPathFinder):
    """Finds ``mujoco.mjx.warp`` as the path finder does, with :class:`_QuietWarpLoader`."""

    def find_spec(self, name: str, path: Any, target: Any = None) -> Any:
        if name != _WARP_MODULE:
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path, target)
        if spec is not None and spec.loader is not None:
            spec.loader = _QuietWarpLoader(spec.loader)
        return spec


if _WARP_MODULE not in sys.modules and not any(
    isinstance(f, _QuietWarpFinder) for f in sys.meta_path
):
    sys.meta_path.insert(0, _QuietWarpFinder())
