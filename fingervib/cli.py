"""The ``fingervib`` command line.

Every verb takes the common options ``--preset coarse|default|fine``, ``--config FILE.toml`` and
``--out DIR``. Verbs whose stage is not built yet exit with status 3 and say so; they never
write placeholder results.
"""
from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading
import textwrap
from pathlib import Path

from fingervib.config import check_grip_level, load_config
from fingervib.errors import BadInputError, ConfigError, NotImplementedStage, Terminated
from fingervib.progress import disable_progress, enable_progress

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_NOT_IMPLEMENTED = 0, 1, 2, 3

VERBS: dict[str, tuple[str, str]] = {
    "run": ("The main job: mesh → preload at every grip level → sweeps ([solver] method: a "
            "reduced basis by default, or direct) → reduced models → "
            "FMU → co-simulation check, all written to --out.",
            "fingervib run --preset default --out fingervib-out"),
    "mesh": ("Build (or load from the cache) the finger mesh of a preset and write it as VTU.",
             "fingervib mesh --preset coarse --out out/"),
    "preload": ("Static grip preload at one grip level; writes the deformed state.",
                "fingervib preload --grip 30 --preset coarse --out out/"),
    "sweep": ("Steady-state sweep 10–5000 Hz at one or more grip levels: "
              "transmissibility_<G>N.csv, summary.json, PNG and VTU.",
              "fingervib sweep --grip 30 --preset coarse --out out/"),
    "calibrate": ("Calibrate densities, soft-tissue stiffness and damping against the paper's "
                  "30 N results.", "fingervib calibrate --preset default --out out/"),
    "build-fmu": ("Build FingerFE.fmu (pythonfmu) and, where gcc is installed, FingerFE_native.fmu "
                  "(the same model in plain C, no Python needed by the FMI tool) from the reduced "
                  "models of the preloaded finger.",
                  "fingervib build-fmu --preset coarse --out out/"),
    "cosim": ("Co-simulate the finger FMU with the palm/arm block (fmpy master; the handle's motion "
              "prescribed, stepped sine along x, y, z) and compare with the direct harmonic "
              "solve at every grip level: cosim_vs_direct.png and summary.json's 'cosim'.",
              "fingervib cosim --preset coarse --out out/"),
    "exposure": ("ISO 5349-1 frequency-weighted acceleration a_hw (Wh of ISO 8041-1) of a tool's "
                 "handle spectrum (CSV frequency_Hz,acceleration_rms_m_s2: one-third-octave "
                 "band rms values or a narrow-band spectrum) at each finger segment, through the "
                 "transmissibility curves of an earlier run in --from; writes exposure.json "
                 "into --out.",
                 "fingervib exposure --spectrum tool.csv --from out/ --out out/"),
    "study": ("A design study: a grid ([grid] key = [values], their product) or a list of "
              "config overlays ([[point]]) in STUDY.toml, each point a preload (if on) + sweep "
              "at its grip levels, run as tasks on Dask distributed (a LocalCluster, or "
              "--scheduler); writes results.csv/.parquet (one row per point and grip level), "
              "the figures and points/<id>/ curves into --out. Rerunning resumes.",
              "fingervib study --spec examples/covering_study_fast.toml --out study/"),
    "report": ("Redraw transmissibility.png from the transmissibility_<G>N.csv files of a previous "
               "--out directory (nothing is recomputed).",
               "fingervib report --out out/"),
}


def _common(p: argparse.ArgumentParser, preset: bool = True) -> None:
    _preset(p, default="default" if preset else None)
    p.add_argument("--config", type=Path, default=None,
                   help="TOML file laid over the embedded default configuration")
    p.add_argument("--out", type=Path, default=Path("fingervib-out"),
                   help="output directory (default: fingervib-out/)")
    p.add_argument("--cache-dir", type=Path, default=None,
                   help="cache directory (default: $FINGERVIB_CACHE or ~/.cache/fingervib)")
    p.add_argument("--quiet", action="store_true",
                   help="no per-step progress lines from fe_core (preload load steps, ROM fits)")


def _preset(p: argparse.ArgumentParser, default: str | None) -> None:
    p.add_argument("--preset", choices=("coarse", "default", "fine"), default=default,
                   help="mesh preset (coarse: tests, seconds; default; fine: convergence checks)"
                        + ("" if default else "; default: the spec's [study] preset"))


def _grip_arg(text: str) -> float:
    try:
        return check_grip_level(float(text))
    except (ValueError, ConfigError) as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fingervib",
        description="Hybrid FE finger gripping a vibrating handle: grip force and vibration "
                    "transmissibility (FE core, lumped palm/arm and shaker, FMI co-simulation).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n" + "\n".join(f"  {ex}" for _, ex in VERBS.values()))
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    for verb, (desc, example) in VERBS.items():
        p = sub.add_parser(verb, help=desc.split(":")[0].split(";")[0],
                           description=textwrap.fill(desc, 88),
                           epilog=f"example:\n  {example}",
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        _common(p, preset=verb != "study")  # a study's preset is its spec's unless given
        if verb in ("preload", "sweep"):
            p.add_argument("--grip", type=_grip_arg, action="append", default=None,
                           metavar="N", help="grip force target in N, 10–60 (repeatable; "
                                             "default: the config's levels, 15 30 50)")
        if verb == "exposure":
            p.add_argument("--spectrum", type=Path, required=True, metavar="CSV",
                           help="handle acceleration spectrum, frequency_Hz,acceleration_rms_m_s2")
            p.add_argument("--from", dest="from_dir", type=Path, required=True, metavar="DIR",
                           help="output directory of an earlier sweep or run "
                                "(its transmissibility_<G>N.csv files)")
            p.add_argument("--unity-below-range", action="store_true",
                           help="take T = 1 below the run's lowest frequency (the finger moves "
                                "with the handle there) instead of refusing those bands")
        if verb == "study":
            p.add_argument("--spec", type=Path, required=True, metavar="STUDY.toml",
                           help="the study: [study], [base], [grid] and/or [[point]] tables")
            p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                           help="an existing Dask scheduler (its workers must see --out and "
                                "the cache directory); default: a LocalCluster on this machine")
            p.add_argument("--workers", type=int, default=None, metavar="N",
                           help="LocalCluster workers (default: one per core; one thread each)")
        if verb == "sweep":
            p.add_argument("--n-freq", type=int, default=None,
                           help="number of log-spaced frequencies (default: config)")
            p.add_argument("--no-vtu", action="store_true", help="skip the VTU export")
    return parser


def _dispatch(args: argparse.Namespace) -> int:
    from fingervib import verbs  # imported late: --help stays fast and light

    from fingervib.preflight import check_args

    config = load_config(args.config)
    verb = getattr(verbs, args.verb.replace("-", "_"), None)
    if verb is None:
        raise NotImplementedStage(f"'fingervib {args.verb}' is not implemented yet")
    check_args(args.verb, args, config)  # before any computation: flags, --out, the cache
    from fingervib import master_kernel
    from fingervib.cache import default_cache_dir, run_temp_dir
    from fingervib.preflight import NO_CACHE
    master_kernel.set_cache_root(getattr(args, "cache_dir", None))  # the C loop's build dir
    progress = enable_progress(getattr(args, "quiet", False))
    try:
        with contextlib.ExitStack() as stack:
            if args.verb not in NO_CACHE:  # temporaries in the cache: a kill leaves no /tmp
                stack.enter_context(run_temp_dir(getattr(args, "cache_dir", None)
                                                  or default_cache_dir()))
            return int(verb(config, args) or 0)
    finally:  # main() may be called many times in one process (tests): no duplicate lines
        disable_progress(progress)


def _raise_terminated(signum, frame):
    raise Terminated()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.verb is None:
        parser.print_help()
        return EXIT_USAGE
    # SIGTERM → Terminated (a KeyboardInterrupt) in the main thread: the same prompt clean-up
    # as Ctrl-C, then exit 143 (128 + 15); the previous handler is restored (tests call main)
    prev = None
    if threading.current_thread() is threading.main_thread():
        prev = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        return _dispatch(args)
    except Terminated:
        print(f"fingervib {args.verb}: terminated (SIGTERM); completed stages stay in the "
              f"cache.", file=sys.stderr)
        return 143
    except NotImplementedStage as exc:
        print(f"fingervib {args.verb}: {exc}; nothing was written.", file=sys.stderr)
        return EXIT_NOT_IMPLEMENTED
    except ConfigError as exc:
        print(f"fingervib {args.verb}: configuration error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except BadInputError as exc:
        print(f"fingervib {args.verb}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"fingervib {args.verb}: interrupted; completed stages stay in the cache.",
              file=sys.stderr)
        return 130
    except Exception as exc:  # one clear line; the traceback with FINGERVIB_DEBUG=1
        import os
        if os.environ.get("FINGERVIB_DEBUG"):
            raise
        print(f"fingervib {args.verb}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_ERROR
    finally:
        if prev is not None:
            signal.signal(signal.SIGTERM, prev)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
