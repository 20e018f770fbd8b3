"""The ``stdloc`` command line: thin wrappers over the library's public functions.

One module per group of commands (:mod:`~stdloc.cli.build`, :mod:`~stdloc.cli.localize`,
:mod:`~stdloc.cli.evaluate`, :mod:`~stdloc.cli.serve`), their shared arguments in
:mod:`~stdloc.cli.common`.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from stdloc.cli import build, evaluate, localize, serve

__all__ = ["build_parser", "main"]

log = logging.getLogger("stdloc")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``stdloc`` command."""
    from stdloc import __version__

    parser = argparse.ArgumentParser(
        prog="stdloc", description="Visual relocalization with Feature Gaussian Splatting")
    parser.add_argument("--version", action="version", version=f"stdloc {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    for module in (build, localize, evaluate, serve):
        module.register(sub)
    for action in sub._choices_actions:  # each command's --help opens with its summary
        command = sub.choices[action.dest]
        if command.description is None:
            command.description = action.help[:1].upper() + action.help[1:] + "."
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``stdloc`` command."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S")
    # faiss names the CPU build it loads (and the ones it could not) at INFO
    logging.getLogger("faiss.loader").setLevel(logging.WARNING)
    try:
        return int(args.func(args))
    except (FileNotFoundError, FileExistsError, ValueError, ImportError, MemoryError) as exc:
        log.error("%s", exc)
        return 2
    except RuntimeError as exc:
        from stdloc.features.weights import WeightsChecksumError

        if not isinstance(exc, WeightsChecksumError):
            raise
        log.error("%s", exc)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
