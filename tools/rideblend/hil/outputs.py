"""Where a HIL run's results go, written so that no reader ever sees half a run or two runs mixed.

A run writes into fresh staging places and moves them into place only when it has succeeded:

- ``--out DIR``: a staging directory beside DIR (``.DIR.rideblend-partial-*``) that replaces DIR in
  one rename (``renameat2(RENAME_EXCHANGE)``; two renames where the file system lacks it). DIR is
  replaced only if it is empty or holds nothing but what an earlier run wrote (its manifest
  ``.rideblend-hil``, or for an older run only report.md, hil.json, hil_*.png and hil_*.log): a
  user's own file is never deleted.
- ``--log-dir DIR`` outside --out: a staging directory inside DIR; each log is renamed into DIR.
- ``--json FILE`` outside --out: a temporary file beside FILE, renamed over it.

Each location is locked for the whole run (``flock`` on a lock file beside it, which the kernel
releases when the holder dies): a second run on it fails at once, naming the first. On an error or
an interruption nothing is moved, every staging place is removed and the previous run stays as it
was. :class:`Workdir` is the run's private scratch directory in the system temp dir (children's
output, plant records), removed on every exit; one left by a killed run is swept by the next run.
"""
from __future__ import annotations

import ctypes
import errno
import fcntl
import glob
import json
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from fnmatch import fnmatch
from pathlib import Path

from rideblend.options import OptionError

#: The manifest a committed run leaves in its --out directory: what it wrote (so the next run may
#: replace exactly that) and who wrote it.
MANIFEST = ".rideblend-hil"
#: What a run directory written before manifests existed may hold (and nothing else).
LEGACY_RUN_FILES = ("report.md", "hil.json", "hil_*.png", "hil_*.log")
#: Prefix of the scratch directories in the system temp dir.
WORKDIR_PREFIX = "rideblend-hil-"
#: Held (flock) by a live run inside its scratch directory; a directory whose lock nobody holds is stale.
WORKDIR_LOCK = "owner.lock"
PARTIAL = "rideblend-partial-"


class OutputError(OptionError):
    """An output location (--out, --log-dir, --json) cannot take the run; names the flag and path."""


class OutputLockedError(OutputError):
    """Another run holds the location; :attr:`holder` is what it wrote about itself (pid, start, argv)."""

    def __init__(self, message: str, holder: dict) -> None:
        super().__init__(message)
        self.holder = holder


def owner_info() -> dict:
    """Who this run is (written into lock files and the manifest): pid, start time (UTC), command line."""
    return {"pid": os.getpid(), "started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
            "argv": " ".join(["rideblend", *sys.argv[1:]]) if sys.argv and sys.argv[0] else "rideblend hil"}


def holder_text(holder: dict) -> str:
    if not holder.get("pid"):
        return "pid unknown"
    return f"pid {holder['pid']}, started {holder.get('started', '?')}: {holder.get('argv', '?')}"


# --- locks --------------------------------------------------------------------------------------


@dataclass
class Lock:
    """An exclusive flock on ``path`` held through ``fd`` until :meth:`release`."""

    path: Path
    fd: int

    def release(self) -> None:
        if self.fd < 0:
            return
        try:  # remove the file while still holding it, so a waiter never keeps an orphan inode
            st, cur = os.fstat(self.fd), os.stat(self.path)
            if (st.st_dev, st.st_ino) == (cur.st_dev, cur.st_ino):
                os.unlink(self.path)
        except OSError:
            pass
        os.close(self.fd)
        self.fd = -1


def acquire_lock(path: Path, flag: str, target: Path, info: dict) -> Lock:
    """Lock ``path`` for this run or raise OutputLockedError naming the run that holds it.

    The holder writes ``info`` into the file; a file unlinked by its previous holder between our
    open and our flock is detected (inode changed) and opened again.
    """
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            raise OutputError(f"{flag} {target}: cannot create lock file {path}: {exc.strerror or exc}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(fd)
            os.close(fd)
            raise OutputLockedError(f"{flag} {target}: in use by another rideblend hil run ({holder_text(holder)}); "
                                    f"wait for it to end or choose another {flag}", holder) from None
        except OSError as exc:
            os.close(fd)
            raise OutputError(f"{flag} {target}: cannot lock {path}: {exc.strerror or exc}") from None
        try:
            cur = os.stat(path)
        except FileNotFoundError:
            cur = None
        st = os.fstat(fd)
        if cur is None or (cur.st_dev, cur.st_ino) != (st.st_dev, st.st_ino):
            os.close(fd)  # the previous holder removed it as we opened it: take the new file
            continue
        os.ftruncate(fd, 0)
        os.write(fd, (json.dumps(info) + "\n").encode())
        return Lock(path, fd)


def _read_holder(fd: int) -> dict:
    try:
        text = os.pread(fd, 4096, 0).decode(errors="replace")
        holder = json.loads(text)
        return holder if isinstance(holder, dict) else {}
    except (OSError, ValueError):
        return {}  # the holder has not written itself yet


# --- file-system helpers --------------------------------------------------------------------------

_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2); False where the C library or file system lacks it."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _as_if_created(path: Path, mode: int) -> Path:
    """Give a mkdtemp/mkstemp result (private, 0700/0600) the mode a plain mkdir/open would have."""
    os.chmod(path, mode & ~_umask())
    return path


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        try:
            path.unlink()
        except OSError:
            pass


def _sweep(directory: Path, pattern: str) -> None:
    """Remove what a dead run left (only called while holding the lock of what it belongs to)."""
    for p in directory.glob(pattern):  # pattern: a glob.escape'd name and a wildcard
        _remove(p)


def _first_missing(path: Path) -> Path | None:
    """The outermost ancestor of ``path`` (or itself) that does not exist: what mkdir(parents) creates."""
    missing = None
    for p in (path, *path.parents):
        if p.exists():
            break
        missing = p
    return missing


def _files_under(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if not p.is_dir())


def _is_under(path: Path, root: Path | None) -> bool:
    return root is not None and (path == root or root in path.parents)


def _replaceable(out: Path) -> str | None:
    """None if ``out`` may be replaced by a run; else the first entry that forbids it."""
    manifest = out / MANIFEST
    if manifest.exists():
        try:
            listed = set(json.loads(manifest.read_text())["files"])
        except (OSError, ValueError, KeyError, TypeError):
            return MANIFEST + " (unreadable)"
        for rel in _files_under(out):
            if rel != MANIFEST and rel not in listed:
                return rel
        return None
    for p in sorted(out.iterdir()):
        if p.is_dir() or not any(fnmatch(p.name, pat) for pat in LEGACY_RUN_FILES):
            return p.name
    return None


# --- the run's outputs ----------------------------------------------------------------------------


@dataclass
class RunOutputs:
    """The staging places of one run, its locks, and how to commit or discard them.

    Build with :meth:`plan` (checks, locks and creates everything before any child starts); write
    into :attr:`out_dir` / :attr:`log_dir` / :meth:`write_json`; :meth:`commit` on success;
    :meth:`close` always (removes what was not committed, releases the locks).
    """

    out: Path | None = None
    out_stage: Path | None = None
    logs: Path | None = None
    logs_stage: Path | None = None  # None when the logs are staged inside out_stage
    json_path: Path | None = None
    json_stage: Path | None = None
    info: dict = field(default_factory=owner_info)
    locks: list[Lock] = field(default_factory=list)
    created: list[Path] = field(default_factory=list)
    committed: bool = False

    @classmethod
    def plan(cls, out: Path | None, log_dir: Path | None, json_path: Path | None,
             log_flag: str = "--log-dir") -> "RunOutputs":
        """Check, lock and stage every location; OutputError (naming flag and path) if one cannot be used.

        ``log_flag`` names where ``log_dir`` came from in errors (it may default to --json's directory).
        """
        self = cls()
        try:
            if out is not None:
                self._plan_out(Path(os.path.realpath(out)))
            if json_path is not None:  # before the logs: their directory may be --json's, created by nobody
                self._plan_json(Path(os.path.realpath(json_path)))
            if log_dir is not None:
                self._plan_logs(Path(os.path.realpath(log_dir)), log_flag)
        except BaseException:
            self.close()
            raise
        return self

    def _mkdir(self, flag: str, target: Path, path: Path) -> None:
        missing = _first_missing(path)
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            where = "" if path == target else f" {path}"
            raise OutputError(f"{flag} {target}: cannot create directory{where}: {exc.strerror or exc}") from None
        if missing is not None:
            self.created.append(missing)

    def _plan_out(self, out: Path) -> None:
        if out.exists() and not out.is_dir():
            raise OutputError(f"--out {out}: is not a directory")
        self._mkdir("--out", out, out.parent)
        self.locks.append(acquire_lock(out.parent / f".{out.name}.rideblend-lock", "--out", out, self.info))
        _sweep(out.parent, f".{glob.escape(out.name)}.{PARTIAL}*")
        if out.exists():
            bad = _replaceable(out)
            if bad is not None:
                raise OutputError(f"--out {out}: holds {bad!r}, which no rideblend hil run wrote; a run replaces "
                                  f"its --out directory whole: choose a new or empty directory")
            if not os.access(out, os.W_OK | os.X_OK):
                raise OutputError(f"--out {out}: directory is not writable (a run replaces it)")
        try:
            self.out_stage = _as_if_created(Path(tempfile.mkdtemp(prefix=f".{out.name}.{PARTIAL}", dir=out.parent)), 0o777)
        except OSError as exc:
            raise OutputError(f"--out {out}: cannot write in {out.parent}: {exc.strerror or exc}") from None
        self.out = out

    def _plan_logs(self, logs: Path, flag: str) -> None:
        self.logs = logs
        if _is_under(logs, self.out):
            (self.out_stage / logs.relative_to(self.out)).mkdir(parents=True, exist_ok=True)
            return
        if logs.exists() and not logs.is_dir():
            raise OutputError(f"{flag} {logs}: is not a directory")
        self._mkdir(flag, logs, logs)
        self.locks.append(acquire_lock(logs / ".rideblend-hil.lock", flag, logs, self.info))
        _sweep(logs, f".{PARTIAL}*")
        try:
            self.logs_stage = Path(tempfile.mkdtemp(prefix=f".{PARTIAL}", dir=logs))
        except OSError as exc:
            raise OutputError(f"{flag} {logs}: cannot write in it: {exc.strerror or exc}") from None

    def _plan_json(self, js: Path) -> None:
        self.json_path = js
        if js.is_dir() or js == self.out:
            raise OutputError(f"--json {js}: is a directory, expected a file name")
        if _is_under(js, self.out):
            return  # written inside the staged --out
        if not js.parent.is_dir():
            raise OutputError(f"--json {js}: directory {js.parent} does not exist")
        self.locks.append(acquire_lock(js.parent / f".{js.name}.rideblend-lock", "--json", js, self.info))
        _sweep(js.parent, f".{glob.escape(js.name)}.{PARTIAL}*")
        try:
            fd, name = tempfile.mkstemp(prefix=f".{js.name}.{PARTIAL}", dir=js.parent)
        except OSError as exc:
            raise OutputError(f"--json {js}: cannot write in {js.parent}: {exc.strerror or exc}") from None
        os.close(fd)
        self.json_stage = _as_if_created(Path(name), 0o666)

    # -- while the run goes on --

    @property
    def out_dir(self) -> Path | None:
        """Where report.md, hil.json and the figures are written (the staged --out)."""
        return self.out_stage

    @property
    def log_dir(self) -> Path | None:
        """Where the recorders write their logs (staged), or None when the run keeps no log."""
        if self.logs is None:
            return None
        if self.logs_stage is not None:
            return self.logs_stage
        return self.out_stage / self.logs.relative_to(self.out)

    def final(self, staged: Path) -> Path | None:
        """Where a staged file will be once committed (None if it is in no staging place)."""
        staged = Path(staged)
        for stage, dest in ((self.logs_stage, self.logs), (self.out_stage, self.out)):
            if stage is not None and _is_under(staged, stage):
                return dest / staged.relative_to(stage)
        return None

    def write_json(self, text: str) -> None:
        """Stage the --json text (written over the old file only by :meth:`commit`)."""
        if self.json_path is None:
            return
        target = self.json_stage
        if target is None:  # inside --out
            target = self.out_stage / self.json_path.relative_to(self.out)
            target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(text)

    # -- the end --

    def commit(self) -> None:
        """Move everything into place: the logs, then --out (one rename), then --json.

        Each step is atomic; a reader between two of them sees the old report with the new logs for
        that instant at most (the logs come first, so a report never names a log not yet there).
        """
        if self.logs_stage is not None:
            for p in sorted(self.logs_stage.iterdir()):
                os.replace(p, self.logs / p.name)
        if self.out_stage is not None:
            manifest = {**self.info, "files": _files_under(self.out_stage)}
            (self.out_stage / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
            if self.out.exists():
                if not _exchange(self.out_stage, self.out):
                    old = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.{PARTIAL}old-", dir=self.out.parent))
                    os.replace(self.out, old / "run")
                    os.replace(self.out_stage, self.out)
                    self.out_stage = old
                # else: out_stage now holds the old run, removed by close()
            else:
                os.replace(self.out_stage, self.out)
                self.out_stage = None
        if self.json_stage is not None:
            os.replace(self.json_stage, self.json_path)
            self.json_stage = None
        self.committed = True

    def close(self) -> None:
        """Remove every staging place still there, release the locks, remove empty dirs created for nothing."""
        for p in (self.out_stage, self.logs_stage, self.json_stage):
            if p is not None:
                _remove(p)
        self.out_stage = self.logs_stage = self.json_stage = None
        for lock in reversed(self.locks):
            lock.release()
        self.locks.clear()
        if not self.committed:
            for d in reversed(self.created):
                _remove_empty_tree(d)
        self.created.clear()

    def __enter__(self) -> "RunOutputs":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _remove_empty_tree(top: Path) -> None:
    """Remove ``top`` and its subdirectories if they hold no file (what mkdir(parents) made for a failed run)."""
    for d in sorted((p for p in top.rglob("*") if p.is_dir()), key=lambda p: len(p.parts), reverse=True):
        try:
            d.rmdir()
        except OSError:
            return
    try:
        top.rmdir()
    except OSError:
        pass


# --- the scratch directory ------------------------------------------------------------------------


class Workdir:
    """A run's private scratch directory in the system temp dir, removed on every exit.

    It holds a lock file (flock held by the run) so that :func:`sweep_workdirs` can tell a live
    run's directory from one a killed run left: the lock file is created under a temporary name,
    locked, then renamed into place, so it is never seen unlocked while its run lives.
    """

    def __init__(self) -> None:
        sweep_workdirs()
        self.path = Path(tempfile.mkdtemp(prefix=WORKDIR_PREFIX))
        tmp = self.path / f".{WORKDIR_LOCK}.tmp"
        self._fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        fcntl.flock(self._fd, fcntl.LOCK_EX)
        os.rename(tmp, self.path / WORKDIR_LOCK)

    def close(self) -> None:
        if self._fd >= 0:
            shutil.rmtree(self.path, ignore_errors=True)
            os.close(self._fd)
            self._fd = -1

    def __enter__(self) -> Path:
        return self.path

    def __exit__(self, *exc) -> None:
        self.close()


def sweep_workdirs(tmp: Path | None = None) -> list[Path]:
    """Remove scratch directories of runs that died without cleaning up (their lock is free).

    Only directories holding our lock file are considered: anything else in the temp dir is not ours.
    """
    removed = []
    for d in Path(tmp or tempfile.gettempdir()).glob(f"{WORKDIR_PREFIX}*"):
        lock = d / WORKDIR_LOCK
        try:
            fd = os.open(lock, os.O_RDONLY | os.O_CLOEXEC)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue  # a live run holds it
        shutil.rmtree(d, ignore_errors=True)
        os.close(fd)
        removed.append(d)
    return removed
