"""The ``fingervib`` console script's entry point (``[project.scripts]``).

``fingervib.cli`` imports the configuration, and with it numpy and scipy (~0.6 s, more on a
loaded machine), before its ``main()`` catches anything: a Ctrl-C in that time printed a
Python traceback from the middle of an import instead of one line and exit 130 (issue 24).
This module imports only the standard library (and ``fingervib.errors``), sets SIGTERM to
raise like ``cli.main()`` does, and catches the interrupt around everything else: the heavy
imports, the argument parsing, the run. ``fingervib.cli.main`` handles the interrupts of a run itself (with the
verb's own line); this catches those that arrive before or after it.
"""
from __future__ import annotations

import signal
import sys
import threading

from fingervib.errors import Terminated  # the standard library only


def _raise_terminated(signum, frame):
    raise Terminated()


def _verb(argv: list[str]) -> str:
    """``" sweep"`` for ``fingervib sweep ...`` (the first word not an option), else ``""``."""
    for a in argv:
        if not a.startswith("-"):
            return f" {a}" if a.replace("-", "").isalpha() and a.islower() else ""
    return ""


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        from fingervib.cli import main as cli_main
        return cli_main(argv)
    except KeyboardInterrupt as exc:  # Terminated is one too
        if isinstance(exc, Terminated):
            print(f"fingervib{_verb(argv)}: terminated (SIGTERM); completed stages stay in "
                  f"the cache.", file=sys.stderr)
            return 143
        print(f"fingervib{_verb(argv)}: interrupted; completed stages stay in the cache.",
              file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
