"""One run per ``--out``: ``summary.json`` written last, as the manifest of the run's files.

Issue 24: a kill during the write phase left a truncated VTU beside a valid-looking
summary.json, and a second run into the same ``--out`` kept the first one's grip levels under
its own ``solver``/``preset``. The rule now (README, Outputs):

- every file is written atomically (``fe_core.atomic``); :class:`OutputSet` records each one's
  sha256;
- when the write phase starts, an existing ``summary.json`` is removed first and
  ``summary.partial.json`` says a run is writing: from then until the end nothing in ``--out``
  claims to be a complete set;
- at the end the files of the previous run's manifest that this run did not write are deleted
  (an ``--out`` holding another run is *replaced whole*, with one line saying so), and
  ``summary.json`` is written last, listing every file with its sha256 and the run's identity
  (verb, preset, config hash, grips, n_freq); ``summary.partial.json`` is removed;
- a run that fails or is interrupted after the write phase started leaves
  ``summary.partial.json`` (``"complete": false``, the files written so far, the error) and no
  ``summary.json``; what the run's finished stages put into the summary is in it too
  (:meth:`OutputSet.progress`, the same keys as in ``summary.json``): a ``run`` stopped in its
  ROM stage keeps its sweeps' ``grip_levels``, ``solver`` and ``mesh`` beside their CSVs.

So ``summary.json`` present ⇔ the listed set is complete and its hashes match.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

from fe_core.atomic import is_temporary
from fingervib.cache import atomic_write_text
from fingervib.progress import log

SUMMARY = "summary.json"
PARTIAL = "summary.partial.json"


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def run_identity(verb: str, preset: str, config, grips=None, n_freq=None) -> dict:
    """What makes two runs the same run: a different identity in ``--out`` is replaced."""
    from fingervib.cache import _jsonable
    from fingervib.labels import grip_label
    blob = json.dumps(_jsonable(dataclasses.asdict(config)), sort_keys=True, default=repr)
    return {"verb": verb, "preset": preset,
            "config_sha256": hashlib.sha256(blob.encode()).hexdigest(),
            "grips": None if grips is None else [grip_label(g) for g in grips],
            "n_freq": None if n_freq is None else int(n_freq)}


def read_summary(path: Path) -> dict:
    """A summary.json as a dict; ``BadInputError`` naming the file if it is not one."""
    from fingervib.errors import BadInputError
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise BadInputError(f"{path} is not a readable summary.json "
                            f"({type(exc).__name__}: {exc})") from None
    if not isinstance(data, dict):
        raise BadInputError(f"{path} is not a summary.json: its top level is not an object")
    return data


def _safe_name(name) -> bool:
    # a manifest names files directly in --out: never follow one elsewhere
    return isinstance(name, str) and name not in ("", ".", "..") and "/" not in name \
        and "\\" not in name and name not in (SUMMARY, PARTIAL)


class OutputSet:
    """The files one run writes into ``out`` (see the module docstring). Use as a context
    manager around the write phase; ``finish(summary)`` ends it."""

    def __init__(self, out: Path, identity: dict):
        self.out, self.identity = Path(out), identity
        self.files: dict[str, dict] = {}
        self.summary: dict = {}  # the finished stages' part of summary.json (progress())
        self.previous: set[str] = set()
        self.finished = False

    def __enter__(self) -> "OutputSet":
        self.out.mkdir(parents=True, exist_ok=True)
        for p in self.out.iterdir():  # left by a writer killed with SIGKILL
            if is_temporary(p.name) and p.is_file():
                p.unlink(missing_ok=True)
        old = None
        for name in (SUMMARY, PARTIAL):
            p = self.out / name
            if p.exists():
                try:
                    old = json.loads(p.read_text(encoding="utf-8"))
                except (OSError, ValueError):
                    old = {}
                if isinstance(old, dict):
                    self.previous |= {n for n in old.get("files", {}) if _safe_name(n)}
        if isinstance(old, dict) and old.get("run") not in (None, self.identity):
            r = old["run"]
            log(f"{self.out} holds another run ({r.get('verb')}, preset {r.get('preset')}, "
                f"grips {r.get('grips')}, n_freq {r.get('n_freq')}): it is replaced whole")
        elif isinstance(old, dict) and old and "run" not in old:
            log(f"{self.out}/{SUMMARY} of an earlier run has no manifest: it is replaced")
        self._write_partial(None)
        (self.out / SUMMARY).unlink(missing_ok=True)
        return self

    def __exit__(self, et, exc, tb):
        if et is not None and not self.finished:
            self._write_partial(exc if exc is not None else et)
        return False

    def path(self, name: str) -> Path:
        return self.out / name

    def record(self, *paths) -> None:
        """Add files already written (atomically) into ``out`` to the manifest."""
        for p in paths:
            if p is None:
                continue
            p = Path(p)
            if p.parent.resolve() != self.out.resolve() or not _safe_name(p.name):
                raise ValueError(f"{p} is not a file directly in {self.out}")
            self.files[p.name] = {"sha256": sha256_of(p), "bytes": p.stat().st_size}

    def progress(self, summary: dict) -> None:
        """A finished stage's part of summary.json: kept, and in summary.partial.json from now
        on (rewritten at once, so a later kill or interrupt cannot lose it)."""
        self.summary.update(summary)
        self._write_partial(None)

    def _write_partial(self, error) -> None:
        doc = {**self.summary, "complete": False, "run": self.identity,
               "files": dict(sorted(self.files.items()))}
        if isinstance(error, BaseException):  # a bare KeyboardInterrupt: its name alone
            doc["error"] = f"{type(error).__name__}: {error}" if str(error) else \
                type(error).__name__
        elif error is not None:
            doc["error"] = str(error)
        atomic_write_text(self.out / PARTIAL, json.dumps(doc, indent=2) + "\n")

    def finish(self, summary: dict) -> dict:
        """Delete what the previous run wrote and this one did not, then write summary.json
        (the manifest) last and remove summary.partial.json."""
        for name in sorted(self.previous - set(self.files)):
            (self.out / name).unlink(missing_ok=True)
        doc = {**self.summary, **summary, "run": self.identity, "complete": True,
               "files": dict(sorted(self.files.items()))}
        atomic_write_text(self.out / SUMMARY, json.dumps(doc, indent=2) + "\n")
        (self.out / PARTIAL).unlink(missing_ok=True)
        self.finished = True
        return doc


def verify(out: Path) -> list[str]:
    """Problems with ``out``'s manifest (empty: summary.json is there and every file it lists
    is present with its sha256)."""
    out = Path(out)
    p = out / SUMMARY
    if not p.exists():
        return [f"no {SUMMARY}"]
    doc = json.loads(p.read_text(encoding="utf-8"))
    bad = []
    for name, info in doc.get("files", {}).items():
        f = out / name
        if not f.exists():
            bad.append(f"{name} missing")
        elif sha256_of(f) != info.get("sha256"):
            bad.append(f"{name} sha256 differs")
    return bad


def update_manifest(out: Path, *paths) -> None:
    """After a derived verb (``report``, ``exposure``) rewrote or added files in ``out``: the
    manifest of the run there, if any, lists their new hashes (summary.json stays true)."""
    out = Path(out)
    p = out / SUMMARY
    if not p.exists():
        return
    doc = read_summary(p)
    if "files" not in doc:
        return
    for f in paths:
        f = Path(f)
        if f.parent.resolve() == out.resolve() and _safe_name(f.name):
            doc["files"][f.name] = {"sha256": sha256_of(f), "bytes": f.stat().st_size}
    doc["files"] = dict(sorted(doc["files"].items()))
    atomic_write_text(p, json.dumps(doc, indent=2) + "\n")

