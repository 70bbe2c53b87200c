"""``python -m faultquad.train``: the training command line.

:data:`METHODS` registers every method it trains: ref_metarl, ref_sac, noref_sac and
noref_metarl are presets of the PEARL/SAC trainer (:mod:`faultquad.agents.pearl.train`), grbal
and rebal use the model-based one (:mod:`faultquad.agents.mb.train`). :func:`main` resolves the
method of a command line (:func:`resolve_method`) and parses it once with that method's parser.
"""

from __future__ import annotations

import argparse
import sys
import textwrap
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from faultquad.agents.mb import train as mb_train
from faultquad.agents.pearl import train as pearl_train
from faultquad.common.cli import ArgumentParser
from faultquad.envs import faults
from faultquad.training import distributed
from faultquad.training.config import (
    check_resume_flags,
    load_config_file,
    parse_args_and_config,
    stored_method,
)
from faultquad.training.rundir import run_training_cli

PROG = "python -m faultquad.train"
DEFAULT_METHOD = "ref_metarl"


_HELP_HEAD = """\
Train a fault-tolerant quadruped policy. The defaults are a short CPU run of the method;
experiments/configs/gpu_ref_metarl.toml is the GPU configuration (--config FILE).

Methods (--method):
"""
_HELP_TAIL = """\
Every run writes runs/<name>/ (config, metrics, TensorBoard, checkpoints); --resume RUN_DIR
continues a killed run. Reward terms, collection modes and departures from the paper:
docs/training.md.
"""
# (name, summary in --help) of the PEARL/SAC trainer's presets and of the model-based methods
_PEARL_METHODS = (
    (
        "ref_metarl",
        "reference gait + residual SAC with a context encoder, trained on the front-leg locks "
        "(the method)",
    ),
    ("ref_sac", "reference gait + residual SAC, no context, locks drawn from all 8"),
    ("noref_sac", "absolute joint targets around the standing pose, SAC, locks from all 8"),
    ("noref_metarl", "absolute joint targets, context encoder, front-leg locks"),
)
_MB_METHODS = (
    (
        "grbal",
        "learned dynamics adapted by one gradient step + MPC (own options: --method grbal --help)",
    ),
    ("rebal", "recurrent dynamics model + MPC (own options: --method rebal --help)"),
)


def _help_entry(name: str, summary: str) -> str:
    return textwrap.fill(
        summary, 95, initial_indent=f"  {name:<14}", subsequent_indent=" " * 16,
        break_on_hyphens=False,
    )  # fmt: skip


CLI_DESCRIPTION = (
    _HELP_HEAD
    + "".join(_help_entry(*m) + "\n" for m in _PEARL_METHODS + _MB_METHODS)
    + "\n"
    + _HELP_TAIL
)


@dataclass(frozen=True)
class Method:
    """One ``--method`` of the command line: its trainer and how its options are parsed."""

    name: str
    summary: str  # its entry in --help
    config_class: type  # the trainer's config: the command line accepts exactly its fields
    presets: Mapping[str, Mapping[str, Any]]  # the trainer's presets by method name ({}: none)
    train_fn: Callable[..., Path]  # train_fn(config | None, resume=, quiet=, iterations=)
    prog: str  # the parser's name (usage errors show it)
    description: str | None  # of --help
    formatter_class: type[argparse.HelpFormatter]  # of --help
    resume_flags: tuple[str, ...]  # the flags --resume accepts
    multi_process: bool  # joins a multi-process launch (faultquad.training.distributed)


def _pearl(name: str, summary: str) -> Method:
    return Method(
        name, summary, pearl_train.TrainConfig, pearl_train.PRESETS, pearl_train.train, PROG,
        CLI_DESCRIPTION, argparse.RawDescriptionHelpFormatter,
        resume_flags=("--resume", "--quiet", "--iterations", "--preset"), multi_process=True,
    )  # fmt: skip


MB_DESCRIPTION = (
    "Train a model-based baseline (Nagabandi et al. 2019): grbal, a dynamics MLP adapted by a "
    "gradient step on the last transitions, or rebal, a recurrent dynamics model; both plan with "
    "a sampling MPC. See docs/architecture.md (Model-based baselines)."
)


def _mb(name: str, summary: str) -> Method:
    return Method(
        name, summary, mb_train.MBTrainConfig, {}, mb_train.train, f"{PROG} --method grbal|rebal",
        MB_DESCRIPTION, argparse.HelpFormatter,
        resume_flags=("--resume", "--quiet", "--iterations", "--method"), multi_process=False,
    )  # fmt: skip


METHODS: dict[str, Method] = {
    **{name: _pearl(name, summary) for name, summary in _PEARL_METHODS},
    **{name: _mb(name, summary) for name, summary in _MB_METHODS},
}


def _pre_parser() -> argparse.ArgumentParser:
    """The flags that choose the method and its preset. A flag given without a value reads as
    "" (given, no method); the method's parser reports it."""
    pre = ArgumentParser(prog=PROG, add_help=False, allow_abbrev=False)
    for flag in ("--method", "--preset", "--config", "--resume"):
        pre.add_argument(flag, nargs="?", const="", default=None)
    return pre


def _resolve(
    pre: argparse.ArgumentParser, argv: Sequence[str]
) -> tuple[Any, argparse.Namespace, str | None]:
    """(method name, the pre-parsed flags, the ``--resume`` run's stored method or None)."""
    given, _ = pre.parse_known_args(argv)
    stored = stored_method(given.resume) if given.resume else None
    if given.method is not None:
        return given.method, given, stored
    if stored in METHODS:
        return stored, given, stored
    if given.config:
        try:
            data = load_config_file(given.config)
        except (OSError, ValueError) as e:
            pre.error(f"--config {given.config}: {e}")
        return data.get("method", DEFAULT_METHOD), given, stored
    return DEFAULT_METHOD, given, stored


def resolve_method(argv: Sequence[str]) -> Any:
    """The method a command line trains: ``--method``, else the one of the ``--resume`` run,
    else the ``--config`` file's ``method``, else ref_metarl. A name :data:`METHODS` lacks is
    trained (and refused) by ref_metarl's parser; an unreadable config file exits (status 2)."""
    return _resolve(_pre_parser(), argv)[0]


class _AllMethodsParser(ArgumentParser):
    """A parser whose ``--method`` offers every registered method: the PEARL/SAC config's own
    field knows only its four presets, and the model-based ones dispatch before parsing."""

    def add_argument(self, *args: Any, **kwargs: Any) -> argparse.Action:
        if "--method" in args:
            kwargs.update(
                type=str, metavar=None, choices=list(METHODS),
                help=f"the method to train, see Methods above (default: {DEFAULT_METHOD})",
            )  # fmt: skip
        return super().add_argument(*args, **kwargs)


def _parser(method: Method) -> argparse.ArgumentParser:
    parser_class = _AllMethodsParser if method.train_fn is pearl_train.train else ArgumentParser
    parser = parser_class(
        prog=method.prog,
        description=method.description,
        formatter_class=method.formatter_class,
        allow_abbrev=False,
    )
    parser.add_argument("--resume", metavar="RUN_DIR", default=None, help="continue a killed run")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    name, given, stored = _resolve(_pre_parser(), argv)
    method = METHODS.get(name, METHODS[DEFAULT_METHOD])
    if method.multi_process:
        distributed.maybe_initialize_distributed()  # multi-host launchers
    parser = _parser(method)
    if given.preset is None and name in method.presets:  # the method's preset, unless --preset
        argv = argv + ["--preset", name]
    try:
        config, ns = parse_args_and_config(method.config_class, argv, method.presets, parser=parser)
    except (ValueError, faults.FaultSpecError) as e:
        parser.error(str(e))
    preset = getattr(ns, "preset", None)
    preset_method = method.presets[preset]["method"] if preset else None
    if preset_method is not None and config.method != preset_method and not ns.resume:
        source = (
            f"--method {config.method}" if given.method is not None else f"--config {ns.config}"
        )
        parser.error(
            f"--preset {ns.preset} trains the {preset_method} method but {source} names "
            f"method {config.method}; give one of them (--method alone selects its preset)"
        )
    if ns.resume:
        check_resume_flags(parser, argv, method.resume_flags)
        same_trainer = stored in METHODS and METHODS[stored].train_fn is method.train_fn
        if given.method is not None and same_trainer and stored != config.method:
            parser.error(f"--method {config.method} differs from the run's method {stored}")
    return run_training_cli(method.train_fn, config, ns, argv)


if __name__ == "__main__":
    sys.exit(main())
