"""The ``rae-nwm`` command line. Thin: each subcommand parses its flags and calls one function.

Heavy imports happen inside the handlers so ``rae-nwm --help`` stays fast.
"""

from __future__ import annotations

import argparse
import sys


class UserError(Exception):
    """An error the user can act on; printed without a traceback."""


def _add_params(sub):
    p = sub.add_parser("params", help="print the parameter count of a world-model config")
    p.add_argument("--config", default="rae_nwm_b", help="config name in configs/ or a path")

    def run(a):
        from rae_nwm_jax.model.world_model import print_param_count

        print_param_count(a.config)

    p.set_defaults(func=run)


# Each entry adds one subcommand. Keep them in the order `rae-nwm --help` should list them.
_BUILDERS = [
    _add_params,
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rae-nwm", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for add in _BUILDERS:
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except (UserError, FileNotFoundError, ValueError, KeyError) as e:
        # Library code raises these with messages that name the file/key at fault.
        print(f"rae-nwm {args.command}: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
