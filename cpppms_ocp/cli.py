"""Command-line interface: ``cpppms <command> [options]``."""

from __future__ import annotations

import argparse
import sys

import numpy as np

__all__ = ["main"]


def _fmt(v, digits=6) -> str:
    return np.array2string(np.asarray(v), precision=digits, suppress_small=True, max_line_width=120)


def cmd_info(args: argparse.Namespace) -> int:
    from .allocation import Allocator, static_demand
    from .model import CpppmsModel
    from .params import Params

    params = Params.from_toml(args.config, table="params") if args.config else Params()
    model = CpppmsModel(params)
    print(model.summary())
    q = model.home
    w = static_demand(model, q)
    res = Allocator(model, "realtime").solve(q, np.zeros(4), w)
    print(
        f"\nHome pose q = [0, 0, 0, {q[3]:.3f}] at rest (static equilibrium, realtime allocation):"
    )
    print(f"  gravity load g(q)     = {_fmt(w)} (N m, N m, N m, N)")
    print(f"  tensions T            = {_fmt(res.tensions, 3)} N")
    print(f"  pulley angles theta   = {_fmt(res.theta, 5)} rad")
    print(
        f"  pressure P            = {res.pressure:.1f} Pa, "
        f"support force f_p = {res.support_force:.2f} N"
    )
    print(f"  residual |H f - g|    = {res.residual_norm:.2e}; {res.message}")
    return 0 if res.success else 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cpppms", description="CPPPMS toolkit (cpppms-ocp)")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("info", help="model summary and the home-pose equilibrium")
    p.add_argument("--config", help="TOML file with a [params] table")
    p.set_defaults(func=cmd_info)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ValueError as exc:  # bad input: a clear message, no traceback
        print(f"cpppms: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
