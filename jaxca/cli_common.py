"""What every command line of the project shares: the one-line parser, :func:`run_main` and the type parsers.

``python -m jaxca`` (:mod:`jaxca.cli`) and ``python -m calibrate`` build
their parsers from :class:`OneLineParser` and run every command through
:func:`run_main`, so bad input is one line on stderr and exit status 2
everywhere, and Ctrl-C one line and exit status 130.  :func:`seed`,
:func:`pos_int` and :func:`nonneg_int` are ``type=`` callables for
``add_argument``; :func:`add_report_flags` and :func:`report_job` make a
command that measures something and writes ``DIR/<stem>.json`` and
``DIR/<stem>.md`` (the benchmarks).
"""
from __future__ import annotations

import argparse
import json
import os
import sys

from jaxca import compile_cache
from jaxca.outputs import prepare_dir, write_atomic, write_json


class OneLineParser(argparse.ArgumentParser):
    """An argparse parser whose errors are one line and exit status 2."""

    def error(self, message):  # one line, no usage dump
        self.exit(2, f"{self.prog}: error: {message}\n")


def run_main(parser, argv, job, render, interrupted=None) -> int:
    """Parse, run ``job(args) -> dict``, print JSON (``--json``) or ``render(args, out)``.

    A ``ValueError`` or ``OSError`` becomes a one-line message and exit 2;
    Ctrl-C a one-line message (``interrupted(args)``, if given, says what
    was kept and how to go on) and exit 130.  Compiled runners are kept in
    the persistent compilation cache (:mod:`jaxca.compile_cache`;
    ``JAXCA_CACHE_DIR=off`` turns it off); a cache folder that cannot be
    used is one line on stderr after a command that succeeded.
    """
    args = parser.parse_args(argv)
    compile_cache.enable()
    try:
        out = job(args)
    except (ValueError, OSError) as e:
        print(f"{parser.prog}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        extra = interrupted(args) if interrupted else None
        print(f"\n{parser.prog}: interrupted" + (f"; {extra}" if extra else "; no result was written"),
              file=sys.stderr)
        return 130
    print(json.dumps(out, indent=2) if args.json else render(args, out))
    if compile_cache.problem:
        print(f"note: no compilation cache ({compile_cache.problem}; {compile_cache.ENV}=off silences this)",
              file=sys.stderr)
    return 0


def nonneg_int(s):
    """``type=`` for an integer >= 0."""
    v = int(s)
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {v}")
    return v


def pos_int(s):
    """``type=`` for an integer >= 1."""
    v = int(s)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def seed(s):
    """``type=`` for a base seed, an integer in [0, 2**32) (what ``jax.random.key`` takes)."""
    v = int(s)
    if not 0 <= v < 2**32:
        raise argparse.ArgumentTypeError(f"must be in [0, 2**32), got {v}")
    return v


def add_report_flags(sp, quick_help, stem):
    """``--quick``, ``--out DIR`` (writes ``DIR/<stem>.json`` and ``.md``), ``--json`` and ``--quiet``."""
    sp.add_argument("--quick", action="store_true", help=quick_help)
    sp.add_argument("--out", metavar="DIR", default=None, help=f"also write DIR/{stem}.json and DIR/{stem}.md")
    sp.add_argument("--json", action="store_true", help="print one JSON object")
    sp.add_argument("--quiet", action="store_true", help="no progress on stderr")


def report_job(measure, markdown, stem):
    """A ``job`` for :func:`run_main` over :func:`add_report_flags`' flags.

    ``measure(quick=, progress=) -> dict`` is run after ``--out DIR`` is
    made and proved writable; the dict goes to ``DIR/<stem>.json`` and
    ``markdown(dict)`` to ``DIR/<stem>.md``.
    """
    def job(args) -> dict:
        if args.out:
            prepare_dir(args.out)
        rep = measure(quick=args.quick, progress=not args.quiet)
        if args.out:
            write_json(os.path.join(args.out, f"{stem}.json"), rep)
            write_atomic(os.path.join(args.out, f"{stem}.md"), markdown(rep))
        return rep

    return job
