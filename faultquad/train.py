"""``python -m faultquad.train``: the training command line.

The PEARL/SAC trainer is :mod:`faultquad.agents.pearl.train`, GrBAL/ReBAL's
:mod:`faultquad.agents.mb.train`; ``--method grbal|rebal`` (or their runs) go to the latter.
"""

from __future__ import annotations

import argparse
import sys

from faultquad.agents.pearl import train as pearl_train
from faultquad.envs import faults
from faultquad.training import distributed, runs

CLI_DESCRIPTION = """\
Train a fault-tolerant quadruped policy. The defaults are a short CPU run of the method;
experiments/configs/gpu_ref_metarl.toml is the GPU configuration (--config FILE).

Methods (--method):
  ref_metarl    reference gait + residual SAC with a context encoder, trained on the front-leg
                locks (the method)
  ref_sac       reference gait + residual SAC, no context, locks drawn from all 8
  noref_sac     absolute joint targets around the standing pose, SAC, locks from all 8
  noref_metarl  absolute joint targets, context encoder, front-leg locks
  grbal         learned dynamics adapted by one gradient step + MPC (own options: --method
                grbal --help)
  rebal         recurrent dynamics model + MPC (own options: --method rebal --help)

Every run writes runs/<name>/ (config, metrics, TensorBoard, checkpoints); --resume RUN_DIR
continues a killed run. Reward terms, collection modes and departures from the paper:
docs/training.md.
"""


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # the model-based baselines have their own config
    from faultquad.agents.mb import train as mb_train

    if mb_train.handles(argv):
        return mb_train.main(argv)
    # multi-host launchers (faultquad.training.distributed)
    distributed.maybe_initialize_distributed()
    parser = runs.ArgumentParser(
        prog="python -m faultquad.train",
        description=CLI_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        allow_abbrev=False,
    )
    parser.add_argument("--resume", metavar="RUN_DIR", default=None, help="continue a killed run")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    # --method selects the matching preset unless --preset is given explicitly.
    pre = runs.ArgumentParser(prog=parser.prog, add_help=False, allow_abbrev=False)
    pre.add_argument("--method", default="ref_metarl")
    pre.add_argument("--preset", default=None)
    pre.add_argument("--config", default=None)
    known, _ = pre.parse_known_args(argv)
    method_flag = any(a == "--method" or a.startswith("--method=") for a in argv)
    if known.config and not method_flag:
        try:  # a config file's method picks the preset too
            known.method = runs.load_config_file(known.config).get("method", known.method)
        except (OSError, ValueError) as e:
            parser.error(f"--config {known.config}: {e}")
    if known.preset is None and known.method in pearl_train.PRESETS:
        argv = argv + ["--preset", known.method]
    try:
        config, ns = runs.parse_args_and_config(
            pearl_train.TrainConfig, argv, pearl_train.PRESETS, parser=parser
        )
    except (ValueError, faults.FaultSpecError) as e:
        parser.error(str(e))
    preset_method = pearl_train.PRESETS[ns.preset]["method"] if ns.preset else None
    if preset_method is not None and config.method != preset_method and not ns.resume:
        source = f"--method {config.method}" if method_flag else f"--config {ns.config}"
        parser.error(
            f"--preset {ns.preset} trains the {preset_method} method but {source} names "
            f"method {config.method}; give one of them (--method alone selects its preset)"
        )
    if ns.resume:
        runs.check_resume_flags(parser, argv, ("--resume", "--quiet", "--iterations", "--preset"))
    return runs.run_training_cli(pearl_train.train, config, ns, argv)


if __name__ == "__main__":
    sys.exit(main())
