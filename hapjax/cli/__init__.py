"""The ``hapjax`` command line: ``demo``, ``reproduce``, ``track``, ``map``, ``optimize``, ``certify``.

Each subcommand lives in its own module exposing ``HELP``, ``add_arguments(parser)`` and
``run(args) -> int``; this front end only wires them up. It enables float64 before any
computation, and on CPU asks XLA for one device per core (set before jax is imported)
unless ``XLA_FLAGS`` already says otherwise.

Exit status: 0 on success; 2 for every user mistake (a bad argument, a missing or
malformed input file, an unusable output folder), reported as one line on stderr that
names the problem and the remedy, before any computation starts; 130 or 143 when a run is
interrupted by SIGINT or SIGTERM (a map saves its checkpoint first). A user mistake is an
:class:`hapjax._errors.InputError` (what every check raises) or an ``OSError`` on a named
file. Anything else, a plain ``ValueError`` from inside NumPy or JAX included, is an
internal error and shows its traceback (``HAPJAX_TRACEBACK=1`` shows one for user
mistakes too).

Compiled programs are kept in a persistent cache between runs (:mod:`hapjax._compile_cache`;
``HAPJAX_COMPILE_CACHE=0`` turns it off). :func:`main` called from Python leaves it on for
the rest of the process, in the folder of the first call.
"""

from __future__ import annotations

import importlib
import os
import sys

from .. import _compile_cache
from .._errors import InputError
from ._common import HelpFormatter, Parser, one_line

SUBCOMMANDS = {
    "demo": "hapjax.cli._demo",
    "reproduce": "hapjax.cli._reproduce",
    "track": "hapjax.cli._track",
    "map": "hapjax.cli._map",
    "optimize": "hapjax.cli._optimize",
    "certify": "hapjax.cli._certify",
}


def _configure_xla() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={os.cpu_count() or 1}".strip()


_PARSERS: dict = {}


def build_parser() -> Parser:
    """The parser of every subcommand in :data:`SUBCOMMANDS` (built once per set)."""
    key = tuple(SUBCOMMANDS.items())
    if key not in _PARSERS:
        _PARSERS.clear()
        _PARSERS[key] = _build_parser()
    return _PARSERS[key]


def _build_parser() -> Parser:
    parser = Parser(
        prog="hapjax",
        description=(
            "Batched, differentiable analysis of the fixed-Jacobian forward-kinematics estimator "
            "of parallel haptic interfaces: the paper's 5-DOF stylus (the default; its geometry is a "
            "reconstruction of the paper's device, not its published parameters), Gough-Stewart "
            "platforms and delta devices (--geometry FILE.json). Units: mm, degrees, seconds, except "
            "actuator coordinates, in each mechanism's own units (delta motor angles: rad)."
        ),
        epilog=(
            f"Compiled programs are cached between runs in {_compile_cache.folder_in_use() or 'no folder (turned off)'} "
            f"(set {_compile_cache.ENV} to another folder, or to 0 to turn it off; JAX_COMPILATION_CACHE_DIR, "
            f"where set, wins); results do not depend on it."
        ),
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in SUBCOMMANDS.items():
        module = importlib.import_module(module_name)
        p = sub.add_parser(name, help=module.HELP, description=getattr(module, "DESCRIPTION", module.HELP),
                           formatter_class=HelpFormatter)
        module.add_arguments(p)
        p.set_defaults(_module=module)
    return parser


def _user_error(command, err) -> int:
    if os.environ.get("HAPJAX_TRACEBACK"):
        raise err
    print(f"hapjax {command}: error: {one_line(err)}", file=sys.stderr)
    return 2


def main(argv=None) -> int:
    _configure_xla()
    import jax

    jax.config.update("jax_enable_x64", True)
    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    if os.environ.get("HAPJAX_COORDINATOR") and argv[:1] == ["map"] and "--dry-run" not in argv:
        # A multi-process map joins its cluster before anything starts the JAX backend (the
        # parser's defaults build the default geometry); a dry run joins none.
        from ._map import _maybe_distributed

        try:
            _maybe_distributed()
        except InputError as err:
            return _user_error("map", err)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help (0) or a bad command line (2, already reported)
        return e.code if isinstance(e.code, int) else 2
    if args.command is None:
        parser.print_help()
        return 0
    command = args.command + (f" {args.target}" if getattr(args, "target", None) else "")
    cache = _compile_cache.enable()  # before the first compile
    try:
        with _compile_cache.healing(cache):
            return int(args._module.run(args) or 0)
    except InputError as err:  # the library's and the command line's way of saying "bad input"
        return _user_error(command, err)
    except OSError as err:
        if err.filename is None:
            raise
        return _user_error(command, f"cannot use {err.filename}: {err.strerror or err}")
    except KeyboardInterrupt:
        print(f"hapjax {command}: interrupted", file=sys.stderr)
        return 130


def entry() -> None:
    """The ``hapjax`` console script (and ``python -m hapjax``): :func:`main`, then exit.

    Where a command stopped (interrupted, or on an error) while worker threads still ran, say
    a design candidate being scored beside another, the interpreter would wait for them at
    exit, for up to a task's length, and a second Ctrl-C during that wait aborts it with a
    traceback. So then the process ends at once, its output flushed; the threads' outputs are
    temporary files, never a finished output (:mod:`hapjax._files`), and the OS releases the
    folder's lock."""
    import threading

    code = main()
    busy = [t for t in threading.enumerate() if t is not threading.main_thread() and t.is_alive() and not t.daemon]
    if busy:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    entry()
