"""The ``hapjax`` command line: ``demo``, ``reproduce``, ``track``, ``map``, ``optimize``.

Each subcommand lives in its own module exposing ``HELP``, ``add_arguments(parser)`` and
``run(args) -> int``; this front end only wires them up. It enables float64 before any
computation, and on CPU asks XLA for one device per core (set before jax is imported)
unless ``XLA_FLAGS`` already says otherwise.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

SUBCOMMANDS = {
    "demo": "hapjax.cli._demo",
    "reproduce": "hapjax.cli._reproduce",
    "track": "hapjax.cli._track",
    "map": "hapjax.cli._map",
    "optimize": "hapjax.cli._optimize",
}


def _configure_xla() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={os.cpu_count() or 1}".strip()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hapjax",
        description=(
            "Batched, differentiable analysis of the fixed-Jacobian forward-kinematics estimator "
            "of a 5-DOF parallel haptic stylus. The default geometry is a reconstruction of the "
            "paper's device, not its published parameters. Units: mm, degrees, seconds."
        ),
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in SUBCOMMANDS.items():
        module = importlib.import_module(module_name)
        p = sub.add_parser(name, help=module.HELP, description=getattr(module, "DESCRIPTION", module.HELP))
        module.add_arguments(p)
        p.set_defaults(_module=module)
    return parser


def main(argv=None) -> int:
    _configure_xla()
    import jax

    jax.config.update("jax_enable_x64", True)
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return int(args._module.run(args) or 0)
    except ValueError as err:
        print(f"hapjax {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
