"""Files that cannot be damaged by surprise: atomic writes, locked and recorded output folders.

- :func:`atomic_write` (and :func:`write_json`, :func:`staged`) writes to a temporary file
  unique to the call (``tempfile.mkstemp`` in the target's folder, named
  ``.hapjax-tmp-*``), flushes it to disk and moves it over the target with ``os.replace``:
  readers see the old file or the new one, never a torn one, and two processes never share
  a temporary file.
- :class:`OutputFolder` claims a folder for one run: an exclusive ``fcntl.flock`` on
  ``.hapjax.lock`` held for the run's lifetime (the OS drops it when the process dies, so a
  crashed run leaves no stale lock), and a manifest, ``.hapjax-manifest.json``, of every file
  hapjax wrote there with its sha256. A folder that is not empty and has no manifest, an
  output name hapjax did not write (or that changed since), another command's outputs, and
  a finished run with other settings are all refused unless the caller overwrites.

Every problem a user can cause (a path that is a file, a folder that cannot be created or
written, a folder in use) is a :class:`FileProblem` (a ``ValueError``) whose one-line message
names the path and the remedy.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import shutil
import tempfile
from typing import Callable, Iterable

from ._errors import InputError

try:  # POSIX; elsewhere folders are not locked
    import fcntl
except ImportError:  # pragma: no cover
    fcntl = None

#: Prefix of every temporary file or folder hapjax creates next to its outputs.
TEMP_PREFIX = ".hapjax-tmp-"
LOCK_NAME = ".hapjax.lock"
MANIFEST_NAME = ".hapjax-manifest.json"
MANIFEST_FORMAT = 1
#: Names hapjax keeps in an output folder besides the outputs themselves.
BOOKKEEPING = (LOCK_NAME, MANIFEST_NAME)


class FileProblem(InputError):
    """A file or folder the user named cannot be used; the message says why and what to do."""


def _why(err: OSError) -> str:
    return err.strerror or str(err)


def _fsync_dir(folder: str) -> None:
    try:
        fd = os.open(folder or ".", os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _write_problem(path: str, err: OSError) -> FileProblem:
    """The :class:`FileProblem` for an ``OSError`` met writing ``path`` (not its temporary file)."""
    folder = os.path.dirname(path) or "."
    if isinstance(err, IsADirectoryError) or os.path.isdir(path):
        return FileProblem(f"cannot write {path}: it is a folder; name a file")
    if not os.path.isdir(folder):
        if os.path.exists(folder):
            return FileProblem(f"cannot write {path}: {folder} is not a folder")
        return FileProblem(f"cannot write {path}: folder {folder} does not exist; create it first")
    return FileProblem(f"cannot write {path}: {_why(err)} in folder {folder}")


def _temp_in(folder: str, name: str, suffix: str = "") -> tuple[int, str]:
    try:
        return tempfile.mkstemp(prefix=f"{TEMP_PREFIX}{name}.", suffix=suffix or ".tmp", dir=folder or ".")
    except OSError as err:
        raise _write_problem(os.path.join(folder, name), err) from None


def _umask_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def _replace(tmp: str, path: str) -> None:
    try:
        os.replace(tmp, path)
    except OSError as err:
        raise _write_problem(path, err) from None


def atomic_write(path: str | os.PathLike, write: Callable, *, text: bool = False) -> None:
    """Call ``write(file)`` on a new temporary file next to ``path`` (binary unless ``text``),
    fsync it, and move it over ``path``; on any error the temporary file is removed and
    ``path`` is left as it was. A folder that is missing or not writable, or a ``path``
    that is a folder: :class:`FileProblem` naming ``path``."""
    try:
        path = os.fspath(path)
    except TypeError:
        raise FileProblem(f"the file name must be text or a path, got {type(path).__name__}") from None
    folder, name = os.path.split(path)
    fd, tmp = _temp_in(folder, name)
    try:
        os.fchmod(fd, _umask_mode())  # mkstemp creates 0600; outputs get the usual mode
        with os.fdopen(fd, "w" if text else "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        _replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_dir(folder)


def json_text(data) -> str:
    """Strict JSON text (no NaN or infinity: ``ValueError``), indented, with a final newline."""
    return json.dumps(data, indent=2, allow_nan=False) + "\n"


def write_json(path: str | os.PathLike, data) -> None:
    """Write ``data`` as strict JSON (:func:`json_text`), atomically."""
    text = json_text(data)
    atomic_write(path, lambda f: f.write(text), text=True)


@contextlib.contextmanager
def staged(path: str | os.PathLike, suffix: str = ""):
    """A temporary path next to ``path`` (ending in ``suffix``, e.g. ``".png"`` for
    matplotlib) to write by name; moved over ``path`` when the block ends without error,
    removed otherwise or when nothing was written."""
    path = os.fspath(path)
    folder, name = os.path.split(path)
    fd, tmp = _temp_in(folder, name, suffix)
    os.close(fd)
    try:
        yield tmp
        if os.path.getsize(tmp) == 0:
            raise OSError(errno.EIO, "nothing was written", tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, _umask_mode())
        _replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_dir(folder)


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


# ----------------------------------------------------------------------------- paths


def check_path_text(path, what: str, kind: str = "folder") -> str:
    """``path`` as a string, or :class:`FileProblem` for an empty name or a NUL byte (the
    message asks for a ``kind``: ``"folder"`` or ``"file"``)."""
    path = os.fspath(path) if isinstance(path, os.PathLike) else path
    if not isinstance(path, str) or not path.strip():
        raise FileProblem(f"{what} is empty: name a {kind}")
    if "\x00" in path:
        raise FileProblem(f"{what} {path!r} contains a NUL character: name a real {kind}")
    return path


def check_folder_target(path, what: str = "--out") -> str:
    """Check, without creating anything, that ``path`` is or can become a writable folder
    (best effort: permissions are checked with ``os.access``). Returns the path."""
    path = check_path_text(path, what)
    if os.path.lexists(path) and not os.path.isdir(path):
        raise FileProblem(f"{what} {path} is an existing file, not a folder: choose another {what}")
    probe = os.path.abspath(path)
    while not os.path.lexists(probe):
        parent = os.path.dirname(probe)
        if parent == probe:
            break
        probe = parent
    if not os.path.isdir(probe):
        raise FileProblem(f"cannot create {what} {path}: {probe} is a file, not a folder; choose another {what}")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise FileProblem(f"cannot write into {probe} (permission denied): choose another {what}")
    return path


def make_folder(path: str, what: str = "--out") -> bool:
    """Create ``path`` (and its parents) if needed and check that files can be created in it;
    returns whether it was created. :class:`FileProblem` otherwise."""
    check_folder_target(path, what)
    created = not os.path.isdir(path)
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as err:
        raise FileProblem(f"cannot create output folder {path}: {_why(err)}; choose another {what}") from None
    try:
        fd, tmp = _temp_in(path, "probe")
        os.close(fd)
        os.unlink(tmp)
    except OSError as err:
        if created:
            with contextlib.suppress(OSError):
                os.rmdir(path)
        raise FileProblem(f"cannot write into output folder {path}: {_why(err)}; choose another {what}") from None
    return created


# ------------------------------------------------------------------------ the manifest


def read_manifest(folder: str) -> dict | None:
    """The folder's manifest, ``None`` when it has none, :class:`FileProblem` when damaged."""
    path = os.path.join(folder, MANIFEST_NAME)
    if not os.path.lexists(path):
        return None
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
        files = data["files"]
        ok = (data.get("format") == MANIFEST_FORMAT and isinstance(data.get("command"), str)
              and isinstance(files, dict) and all(isinstance(v, list) and all(isinstance(h, (str, type(None))) for h in v)
                                                  for v in files.values())
              and isinstance(data.get("fingerprint"), (str, type(None))) and isinstance(data.get("complete"), bool)
              and isinstance(data.get("accepted", []), list))
    except (OSError, ValueError, KeyError, TypeError, AttributeError, RecursionError):
        ok = False
    if not ok:
        raise FileProblem(f"{path} is damaged (not a hapjax manifest): rerun with --overwrite to replace "
                          f"the outputs in {folder}")
    return data


def _owned(folder: str, name: str, hashes: list) -> bool:
    """Whether ``folder/name`` is the file hapjax recorded (any of the recorded hashes;
    ``None``: a file that checks itself, e.g. a checkpoint with its own checksum)."""
    path = os.path.join(folder, name)
    if not os.path.isfile(path) or os.path.islink(path):
        return False
    if None in hashes:
        return True
    try:
        return sha256_file(path) in hashes
    except OSError:
        return False


class OutputFolder:
    """An output folder claimed by this process for one run of ``command``.

    Use :meth:`claim` (or ``with OutputFolder.claim(...) as folder``); write every output
    through :meth:`write`, :meth:`write_json` or :meth:`stage`, which record it in the
    manifest; :meth:`release` (or leaving the ``with`` block) drops the lock.

    Attributes:
        path: the folder.
        previous: the manifest found when claiming (``None``: a new or empty folder, or
            ``overwrite``).
        created: whether the claim created the folder.
    """

    def __init__(self, path: str, command: str, fd: int | None, previous: dict | None, created: bool,
                 accepted: list):
        self.path, self.command, self._fd = path, command, fd
        self.previous, self.created = previous, created
        self.manifest = {"format": MANIFEST_FORMAT, "writer": "hapjax", "command": command, "fingerprint": None,
                         "complete": False, "files": {}, "accepted": accepted}
        self._saved = None
        if previous is not None and previous.get("command") == command:
            self.manifest.update(fingerprint=previous.get("fingerprint"), complete=previous.get("complete", False),
                                 files={k: list(v) for k, v in previous["files"].items()})
            self._saved = json_text(previous)

    # -- claiming
    @classmethod
    def claim(cls, path, command: str, outputs: Iterable[str], *, overwrite: bool = False,
              fingerprint: str | None = None, what: str = "--out", keep_previous: bool = False) -> "OutputFolder":
        """Create (if needed), lock and check the folder ``path`` for ``command``.

        Refused (:class:`FileProblem`) unless ``overwrite``: a folder with files but no
        manifest; any of ``outputs`` present but not written by hapjax, or changed since;
        the outputs of another command; a finished run whose ``fingerprint`` differs
        (unless ``keep_previous``: the caller decides, as the map does for resuming). With
        ``overwrite`` the previous outputs (the manifest's files and ``outputs``) are
        deleted; other files are kept and accepted from then on.
        """
        path = check_path_text(path, what)
        outputs = list(outputs)
        if os.path.isdir(path):  # refuse before creating anything (checked again under the lock)
            cls._check(path, command, outputs, overwrite, fingerprint, what, keep_previous)
        created = make_folder(path, what)
        fd = cls._lock(path, what)
        try:
            previous, accepted = cls._check(path, command, outputs, overwrite, fingerprint, what, keep_previous)
            folder = cls(path, command, fd, previous, created, accepted)
            if overwrite:
                folder._clear(outputs)
            folder._clean_temporaries()
            folder._save_manifest()
        except BaseException:
            if fd is not None:
                os.close(fd)
            if created:
                _remove_if_only_bookkeeping(path)
            raise
        return folder

    @staticmethod
    def _lock(path: str, what: str) -> int | None:
        lock = os.path.join(path, LOCK_NAME)
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
        except OSError as err:
            raise FileProblem(f"cannot create the lock file {lock}: {_why(err)}; choose another {what}") from None
        if fcntl is None:  # pragma: no cover
            return fd
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise FileProblem(f"{path} is in use by another hapjax run: wait for it to finish or choose another {what}") from None
        except OSError as err:
            if err.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
                os.close(fd)
                raise
            # a filesystem without flock (some network mounts): carry on unlocked
        return fd

    @staticmethod
    def _check(path, command, outputs, overwrite, fingerprint, what, keep_previous):
        try:
            previous = read_manifest(path)
        except FileProblem:
            if not overwrite:
                raise
            previous = None
        entries = [e for e in os.listdir(path) if e not in BOOKKEEPING and not e.startswith(TEMP_PREFIX)]
        accepted = list(previous.get("accepted", [])) if previous else []
        for name in outputs:
            p = os.path.join(path, name)
            if os.path.isdir(p):
                raise FileProblem(f"{p} is a folder where hapjax writes a file: move it away or choose another {what}")
        if overwrite:
            keep = [e for e in entries if e not in outputs and not (previous and e in previous["files"])]
            return None, sorted(set(accepted) | set(keep))
        if previous is None:
            if entries:
                shown = ", ".join(repr(e) for e in sorted(entries)[:3]) + (", ..." if len(entries) > 3 else "")
                raise FileProblem(f"{path} is not empty and was not written by hapjax (it holds {shown}): choose a new "
                                  f"or empty {what}, or pass --overwrite to write into it")
            return None, accepted
        if previous["command"] != command:
            raise FileProblem(f"{path} holds the outputs of 'hapjax {previous['command']}': choose another {what} "
                              f"or pass --overwrite to replace them")
        files = previous["files"]
        for name in outputs:
            p = os.path.join(path, name)
            if not os.path.lexists(p):
                continue
            if name not in files:
                raise FileProblem(f"{p} was not written by hapjax: move it away, choose another {what}, "
                                  f"or pass --overwrite to replace it")
            if not _owned(path, name, files[name]):
                raise FileProblem(f"{p} was changed after hapjax wrote it: move it away, choose another {what}, "
                                  f"or pass --overwrite to replace it")
        if (not keep_previous and previous.get("complete") and fingerprint is not None
                and previous.get("fingerprint") not in (None, fingerprint)):
            raise FileProblem(f"{path} holds a finished 'hapjax {command}' run with other arguments: pass --overwrite "
                              f"to replace it or choose another {what}")
        return previous, accepted

    def _clear(self, outputs) -> None:
        names = set(outputs) | set(self.previous["files"] if self.previous else ())
        for name in sorted(names):
            p = os.path.join(self.path, name)
            if os.path.isfile(p) or os.path.islink(p):
                os.unlink(p)
        self.manifest["files"] = {}

    def _clean_temporaries(self) -> None:
        """Remove temporary files and folders left by a killed run (none can be in use: the
        folder is locked, and every hapjax write into it happens under the lock)."""
        for e in os.listdir(self.path):
            if e.startswith(TEMP_PREFIX):
                p = os.path.join(self.path, e)
                with contextlib.suppress(OSError):
                    shutil.rmtree(p) if os.path.isdir(p) and not os.path.islink(p) else os.unlink(p)

    # -- manifest
    def _save_manifest(self) -> None:
        text = json_text(self.manifest)
        if text != self._saved:  # an unchanged folder stays untouched
            atomic_write(os.path.join(self.path, MANIFEST_NAME), lambda f: f.write(text), text=True)
            self._saved = text

    def mark(self, *, fingerprint: str | None = None, complete: bool | None = None) -> None:
        """Record the run's fingerprint and whether it is complete."""
        if fingerprint is not None:
            self.manifest["fingerprint"] = fingerprint
        if complete is not None:
            self.manifest["complete"] = complete
        self._save_manifest()

    def owns(self, name: str) -> bool:
        """Whether ``name`` is a file of the manifest, unchanged since hapjax wrote it."""
        hashes = self.manifest["files"].get(name)
        return hashes is not None and _owned(self.path, name, hashes)

    def join(self, name: str) -> str:
        return os.path.join(self.path, name)

    # -- writing
    def _publish(self, name: str, tmp: str, self_checked: bool) -> None:
        """Move ``tmp`` to the output ``name``, recording its hash in the manifest first
        (next to the old one until the move is done, so that a crash at any moment leaves
        a file the manifest recognises)."""
        new = None if self_checked else sha256_file(tmp)
        files = self.manifest["files"]
        pending = [new] + [h for h in files.get(name, []) if h != new]
        if files.get(name) != pending:
            files[name] = pending
            self._save_manifest()
        os.replace(tmp, self.join(name))
        _fsync_dir(self.path)
        if files[name] != [new]:
            files[name] = [new]
            self._save_manifest()

    def write(self, name: str, write: Callable, *, text: bool = False, self_checked: bool = False) -> str:
        """Write the output ``name`` with ``write(file)`` (atomically, recorded); returns its
        path. ``self_checked``: the file carries its own checksum (not hashed here)."""
        fd, tmp = _temp_in(self.path, name)
        try:
            os.fchmod(fd, _umask_mode())
            with os.fdopen(fd, "w" if text else "wb") as f:
                write(f)
                f.flush()
                os.fsync(f.fileno())
            self._publish(name, tmp, self_checked)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
        return self.join(name)

    def write_json(self, name: str, data) -> str:
        text = json_text(data)
        return self.write(name, lambda f: f.write(text), text=True)

    @contextlib.contextmanager
    def stage(self, name: str):
        """A temporary path (same suffix as ``name``) to write ``name`` by path, e.g. with
        matplotlib's ``savefig``; published when the block ends and the file is not empty."""
        suffix = os.path.splitext(name)[1]
        fd, tmp = _temp_in(self.path, name, suffix)
        os.close(fd)
        try:
            yield tmp
            if os.path.getsize(tmp) == 0:  # nothing drawn (e.g. matplotlib missing)
                os.unlink(tmp)
                return
            os.chmod(tmp, _umask_mode())
            self._publish(name, tmp, False)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise

    @contextlib.contextmanager
    def staging_folder(self):
        """A private temporary folder inside the output folder (removed afterwards), for
        writers that choose their own file names; publish its files with :meth:`adopt`."""
        tmp = tempfile.mkdtemp(prefix=f"{TEMP_PREFIX}stage.", dir=self.path)
        try:
            yield tmp
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    def adopt(self, staged_path: str, name: str | None = None) -> str:
        """Move a file written in :meth:`staging_folder` to the output ``name``."""
        name = name or os.path.basename(staged_path)
        self._publish(name, staged_path, False)
        return self.join(name)

    def remove(self, name: str) -> None:
        p = self.join(name)
        if os.path.lexists(p):
            os.unlink(p)
        if self.manifest["files"].pop(name, None) is not None:
            self._save_manifest()

    # -- releasing
    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # drops the flock
            self._fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()
        return False


def _remove_if_only_bookkeeping(path: str) -> None:
    """Remove a folder this process created when it holds nothing but hapjax's bookkeeping."""
    try:
        entries = os.listdir(path)
        if all(e in BOOKKEEPING or e.startswith(TEMP_PREFIX) for e in entries):
            for e in entries:
                p = os.path.join(path, e)
                shutil.rmtree(p) if os.path.isdir(p) and not os.path.islink(p) else os.unlink(p)
            os.rmdir(path)
    except OSError:
        pass
