"""What every subcommand shares: the parser, argument types, strict input files, outputs, progress.

- :class:`Parser` reports a bad command line as one line (``hapjax map: error: ... (see
  'hapjax map --help')``) and reads values that start with ``-`` and a digit as values, so
  ``--azimuth -20,20`` works as written.
- :class:`HelpFormatter` shows every default in ``--help``.
- :func:`read_json` reads a user's JSON file strictly (regular file, bounded size, UTF-8, no
  NaN or infinity, no duplicate keys); :func:`load_geometry` and :func:`load_nominals` build
  on it. Every problem is a ``ValueError`` naming the option, the file and what is wrong.
- :func:`add_output_arguments` and :func:`claim_output` give ``--out``, ``--overwrite`` and
  ``--dry-run`` the same meaning everywhere (:class:`hapjax._files.OutputFolder`).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import re
import stat
import sys
import threading

from .. import _files
from .._errors import InputError

#: Largest JSON input file read, bytes.
MAX_JSON_BYTES = 16 * 2**20
#: Largest integer literal accepted in a JSON input (digits).
MAX_INT_DIGITS = 300


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Appends ``(default: ...)`` to every option with a meaningful default (not ``None``,
    ``False`` or a suppressed one); help texts that state their default themselves are kept."""

    def _get_help_string(self, action):
        text = action.help or ""
        if ("%(default)" in text or "(default" in text or not action.option_strings
                or action.default is None or action.default is False or action.default == argparse.SUPPRESS):
            return text
        return text + " (default: %(default)s)"


class Parser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` with one-line errors and negative numbers as values."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)
        # argparse only takes "-5" or "-.5" for a value; "-20,20", "-1e3" and "-5.5" too.
        self._negative_number_matcher = re.compile(r"^-\.?\d")

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {one_line(message)} (see '{self.prog} --help')\n")

    def parse_args(self, args=None, namespace=None):
        # Unknown arguments are found by the top parser; the remedy is the subcommand's help.
        ns, extras = self.parse_known_args(args, namespace)
        if extras:
            cmd = " ".join(str(c) for c in (getattr(ns, "command", None), getattr(ns, "target", None)) if c)
            prog = f"{self.prog} {cmd}" if cmd else self.prog
            self.exit(2, f"{prog}: error: unrecognized arguments: {one_line(' '.join(extras))} (see '{prog} --help')\n")
        return ns

    def _get_values(self, action, arg_strings):
        # argparse drops a lone "--" from an option's values, which leaves "--x=--" an empty
        # list where one value belongs.
        if action.option_strings and action.nargs is None and [a for a in arg_strings if a != "--"] == []:
            raise argparse.ArgumentError(action, "expected one argument")
        return super()._get_values(action, arg_strings)


@contextlib.contextmanager
def in_options(names: dict):
    """Re-raise an :class:`InputError` of a settings object with its field names (``names``:
    field -> option, e.g. ``{"MotionSettings.v": "--v"}``) in the command line's words."""
    try:
        yield
    except InputError as err:
        text = str(err)
        for field in sorted(names, key=len, reverse=True):  # "Workspace.centre" before "centre"
            text = re.sub(rf"(?<![\w.-]){re.escape(field)}(?![\w])", names[field], text)
        raise InputError(text) from None


def one_line(text) -> str:
    return " ".join(str(text).split())


# ------------------------------------------------------------------------- argument types


def count(text: str) -> int:
    """An integer, also written like ``1e6``."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if not math.isfinite(v) or v != int(v):
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}")
    try:
        exact = int(text)  # keeps 12345678901234567891 exact
    except ValueError:
        exact = int(v)
    return exact


def real(text: str) -> float:
    """A finite number."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def numbers(n: int | None):
    """``n`` comma-separated finite numbers (any number, at least one, when ``n`` is None)."""

    def parse(text: str) -> tuple:
        want = f"{n} comma-separated" if n else "comma-separated"
        try:
            v = tuple(float(a) for a in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {want} numbers, got {text!r}") from None
        if (n is not None and len(v) != n) or not v or not all(math.isfinite(a) for a in v):
            raise argparse.ArgumentTypeError(f"expected {want} finite numbers, got {text!r}")
        return v

    return parse


def fmt_numbers(values) -> str:
    return ",".join(f"{float(v):g}" for v in values)


def function_default(fn, name: str):
    """The default of parameter ``name`` of ``fn`` (the library's defaults are the command line's)."""
    import inspect

    return inspect.signature(fn).parameters[name].default


def field_default(cls, name: str):
    """The default of the dataclass field ``cls.name`` (the settings classes are the one
    source of the command line's defaults)."""
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory()  # pragma: no cover


def check_range(option: str, value, lo=None, hi=None, what: str = "") -> None:
    """``ValueError`` unless ``lo <= value <= hi`` (either may be ``None``)."""
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        lim = (f"in {lo:g}..{hi:g}" if lo is not None and hi is not None
               else f"at least {lo:g}" if lo is not None else f"at most {hi:g}")
        raise InputError(f"{option} must be {lim}{what}, got {value:g}")


# ----------------------------------------------------------------------------- inputs


def read_json(path, option: str):
    """The JSON value in the file ``path`` named by ``option``, read strictly."""
    name = f"{option} {path}"
    path = _files.check_path_text(path, option, "file")
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise InputError(f"{name} does not exist: check the path") from None
    except OSError as err:
        raise InputError(f"cannot read {name}: {err.strerror or err}") from None
    if stat.S_ISDIR(st.st_mode):
        raise InputError(f"{name} is a folder, not a JSON file: name the file inside it")
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"{name} is not a regular file: name a JSON file")
    if st.st_size > MAX_JSON_BYTES:
        raise InputError(f"{name} is {st.st_size:,} bytes, more than any hapjax input ({MAX_JSON_BYTES:,}): "
                         "check that it is the right file")
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_JSON_BYTES + 1)
    except OSError as err:
        raise InputError(f"cannot read {name}: {err.strerror or err}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise InputError(f"{name} is not UTF-8 text (byte {err.start}): save it as UTF-8 JSON") from None
    if not text.strip():
        raise InputError(f"{name} is empty: it must hold JSON")
    try:
        return json.loads(text, parse_constant=_no_constant, parse_float=_finite_float, parse_int=_bounded_int,
                          object_pairs_hook=_no_duplicates)
    except RecursionError:
        raise InputError(f"{name} is nested too deeply to be a hapjax input") from None
    except ValueError as err:
        raise InputError(f"{name} is not valid JSON: {one_line(err)}") from None


def _no_constant(token):
    raise InputError(f"{token} is not a finite JSON number")


def _finite_float(text):
    v = float(text)
    if not math.isfinite(v):
        raise InputError(f"the number {text} is out of range (not a finite float64)")
    return v


def _bounded_int(text):
    if len(text.lstrip("-")) > MAX_INT_DIGITS:
        raise InputError(f"the integer {text[:20]}... is out of range")
    return int(text)


def _no_duplicates(pairs):
    out = {}
    for k, v in pairs:
        if k in out:
            raise InputError(f"the key {k!r} appears twice")
        out[k] = v
    return out


def load_geometry(path):
    """The mechanism in ``path`` (``--geometry``; its ``"mechanism"`` field names it, the
    stylus when absent), or the stylus's reconstructed default for ``None``."""
    from ..mechanisms._io import default_geometry, geometry_from_dict

    if path is None:
        return default_geometry()
    data = read_json(path, "--geometry")
    try:
        return geometry_from_dict(data)
    except ValueError as err:
        raise InputError(f"--geometry {path}: {one_line(err)}") from None


def load_nominals(path, geometry):
    """``(poses, table)``: the ``(M, n)`` nominal poses in ``path`` (``--nominals``), checked
    against ``geometry``, and the file's selection table (``None`` without one).

    The file is read strictly here (:func:`read_json`), then interpreted by
    :func:`hapjax.mechanisms._io.load_nominals` (a plain list ``[[n numbers], ...]`` or
    ``{"nominal_poses_mm": [...], ...}``); the optional ``count`` and ``mechanism`` must
    agree with the poses and the geometry.
    """
    from ..mechanisms._io import load_nominals as interpret
    from ..mechanisms._io import load_table

    data = read_json(path, "--nominals")
    try:
        arr = interpret(path, geometry)
        table = load_table(path, geometry)
    except ValueError as err:
        raise InputError(f"--nominals: {one_line(err)}") from None
    if isinstance(data, dict):  # load_nominals checked "count"
        mech = data.get("mechanism", geometry.name)
        if mech != geometry.name:
            raise InputError(f"--nominals {path}: the poses are for the {mech!r} mechanism, the geometry is a "
                             f"{geometry.name}")
    return arr, table


def axis_range(text: str) -> tuple:
    """``AXIS=LO,HI`` (``--bounds``): a map coordinate's name and its range."""
    name, sep, rest = text.partition("=")
    if not sep or not name.strip():
        raise argparse.ArgumentTypeError(f"expected AXIS=LO,HI (for instance z=-220,-180), got {text!r}")
    lo, hi = numbers(2)(rest)
    if not lo <= hi:
        raise argparse.ArgumentTypeError(f"expected LO <= HI in {text!r}")
    return name.strip(), (lo, hi)


def add_workspace_bounds(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bounds", type=axis_range, action="append", default=None, metavar="AXIS=LO,HI",
                   help="replace one map coordinate's range in the mechanism's default workspace box about its "
                        "nominal pose (repeatable; stylus axes x,y,z mm and azimuth,elevation degrees; "
                        "gough_stewart x,y,z mm and rx,ry,rz degrees; delta x,y,z mm)")


def workspace_from_bounds(geometry, bounds, option: str = "--bounds"):
    """``geometry.default_workspace()`` (the box about its nominal pose) with the ranges of the
    named map coordinates replaced; ``ValueError`` naming an unknown or repeated axis."""
    import numpy as np

    base = geometry.default_workspace()
    if not bounds:
        return base
    names = tuple(geometry.workspace_axes)
    lo, hi = np.array(base.lower, np.float64), np.array(base.upper, np.float64)
    seen = set()
    for name, (a, b) in bounds:
        if name not in names:
            raise InputError(f"{option} {name}=...: the {geometry.name} map coordinates are {', '.join(names)}")
        if name in seen:
            raise InputError(f"{option} gives {name} twice")
        seen.add(name)
        i = names.index(name)
        lo[i], hi[i] = a, b
    if not np.all(np.abs(np.concatenate([lo, hi])) <= 1e6):
        raise InputError(f"{option}: every range must lie within 1e6 of zero")
    if geometry.name == "stylus":
        from ..mechanisms._workspace import Workspace

        return Workspace(centre=tuple(0.5 * (lo[:3] + hi[:3])), half_widths=tuple(0.5 * (hi[:3] - lo[:3])),
                         azimuth_deg=(lo[3], hi[3]), elevation_deg=(lo[4], hi[4]))
    from ..mechanisms._base import Box

    return Box(tuple(lo), tuple(hi))


# ---------------------------------------------------------------------------- outputs


def add_output_arguments(p: argparse.ArgumentParser, default_out: str) -> None:
    p.add_argument("--out", default=default_out, metavar="DIR", help="output folder")
    p.add_argument("--overwrite", action="store_true",
                   help="replace what DIR holds (earlier outputs, or files hapjax did not write) instead of refusing")
    p.add_argument("--dry-run", action="store_true",
                   help="check the arguments, input files and output folder, say what would run, and stop")


def settings_fingerprint(command: str, **parts) -> str:
    """sha256 of canonical JSON of the settings that determine a command's result."""
    def plain(v):
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return plain(dataclasses.asdict(v))
        if isinstance(v, dict):
            return {str(k): plain(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, float) and not math.isfinite(v):
            return repr(v)
        if v is None or isinstance(v, (bool, int, float, str)):
            return v
        return repr(v)

    return _files.sha256_text(json.dumps({"command": command, **plain(parts)}, sort_keys=True))


def check_output(args, command: str, outputs, fingerprint: str | None = None) -> None:
    """The checks of :func:`claim_output` that change nothing (for ``--dry-run``)."""
    out = _files.check_folder_target(args.out, "--out")
    if os.path.isdir(out):
        _files.OutputFolder._check(out, command, list(outputs), args.overwrite, fingerprint, "--out", False)


def claim_output(args, command: str, outputs, fingerprint: str | None = None) -> _files.OutputFolder:
    """Create, lock and check ``--out`` for ``command`` before any computation."""
    return _files.OutputFolder.claim(args.out, command, outputs, overwrite=args.overwrite, fingerprint=fingerprint)


#: The note every command's help carries (only the default stylus is a reconstruction).
RECONSTRUCTION_NOTE = ("The default geometry is the stylus's, a reconstruction of the paper's device, not its "
                       "published parameters.")


def print_dry_run(command: str, lines, what: str = "the arguments, inputs and output folder are usable") -> int:
    print(f"hapjax {command} --dry-run: {what}")
    for ln in lines:
        print(f"  {ln}")
    return 0


# ---------------------------------------------------------------------------- progress


@contextlib.contextmanager
def elapsed(desc: str, enabled: bool = True):
    """An elapsed-time indicator on stderr (when it is a terminal) for work without its own
    progress report."""
    if not enabled or not sys.stderr.isatty():
        yield
        return
    from tqdm import tqdm

    stop = threading.Event()
    bar = tqdm(total=None, desc=desc, bar_format="{desc}: {elapsed}", dynamic_ncols=True)

    def tick():
        while not stop.wait(0.5):
            bar.refresh()

    t = threading.Thread(target=tick, daemon=True)
    t.start()
    try:
        yield
    finally:
        stop.set()
        t.join()
        bar.close()
