"""The ``jaxflex`` command line.

Each subcommand lives in its own module exposing ``register(subparsers)``, which adds
a parser whose ``func(args) -> int`` runs it. The core's commands (``model``,
``reproduce``) are listed here; packages built on jaxflex add theirs through the entry
point group ``jaxflex.commands`` (``tuning`` and ``benchmarks`` do, in ``pyproject.toml``),
so the core never imports them. Input errors (``ValueError``) are printed as one line and
exit with code 2, before any long computation.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys

import numpy as np

# The core's own subcommands, listed first by --help.
SUBCOMMAND_MODULES = ["jaxflex.cli", "jaxflex.reproduce"]
# Entry point group through which other packages register theirs.
ENTRY_POINT_GROUP = "jaxflex.commands"


def _plugin_registrars() -> list:
    """``register`` functions of the installed ``jaxflex.commands`` entry points, by name."""
    from importlib.metadata import entry_points

    return [ep.load() for ep in sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda ep: ep.name)]


def _model_report(n_elements: int, n_modes: int, cross: bool) -> dict:
    import jaxflex as jf

    params = jf.LinkParams.paper(n_modes)
    model = jf.build_model(params, n_elements, n_modes, pzt_cross_stiffness=cross)
    dec = jf.decouple(model)

    def mat(a):
        return np.asarray(a).tolist()

    return {
        "n_elements": n_elements,
        "n_modes": n_modes,
        "pzt_cross_stiffness": cross,
        "omega_rad_s": mat(model.omega),
        "freq_hz": mat(np.asarray(model.omega) / (2 * np.pi)),
        "phi_tip": mat(model.phi_tip),
        "t_b_m": float(params.t_b),
        "M": mat(model.M),
        "K": mat(model.K),
        "Kp": mat(model.Kp),
        "H": mat(model.H),
        "f": mat(model.f),
        "relative_degree": list(dec.relative_degree),
        "F": mat(dec.F),
        "G": mat(dec.G),
    }


def _print_matrix(name: str, unit: str, a) -> None:
    a = np.asarray(a)
    print(f"{name} [{unit}]")
    for row in a:
        print("  " + "  ".join(f"{v: .5e}" for v in row))


def _run_model(args: argparse.Namespace) -> int:
    report = _model_report(args.n_elements, args.n_modes, not args.diagonal_pzt_stiffness)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"jaxflex model: default preset, {args.n_elements} elements, {args.n_modes} modes")
    print(f"beam thickness t_b = {report['t_b_m'] * 1e3:.3f} mm")
    for i, (w, fz, tip) in enumerate(zip(report["omega_rad_s"], report["freq_hz"], report["phi_tip"]), 1):
        print(f"mode {i}: omega = {w:10.4f} rad/s  ({fz:8.4f} Hz), phi(L) = {tip:.6f}")
    print("q = [theta, a_1, ...]; x = [q, q']; u = [u_m, u_p^1, ...]")
    _print_matrix("M", "kg m^2 | kg m | kg", report["M"])
    _print_matrix("K (beam)", "N/m on the modal block", report["K"])
    _print_matrix("Kp (PZT)", "N/m", report["Kp"])
    _print_matrix("H", "N m s | N s/m", report["H"])
    _print_matrix("f", "N m/V | N/V", report["f"])
    print(f"relative degrees: {report['relative_degree']}")
    _print_matrix("F = -D^-1 C A^2", "V per state unit", report["F"])
    _print_matrix("G = D^-1", "V s^2/m", report["G"])
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "model", help="print the frequencies, matrices and decoupling gains of the default preset"
    )
    p.add_argument("--n-elements", type=int, default=40, help="beam elements (default 40)")
    p.add_argument("--n-modes", type=int, default=2, choices=(1, 2, 3, 4), help="flexible modes (default 2)")
    p.add_argument(
        "--diagonal-pzt-stiffness", action="store_true", help="keep only the diagonal of Kp (the paper's assumption)"
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of tables")
    p.set_defaults(func=_run_model)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxflex", description="Differentiable simulation and gain tuning of a flexible one-link manipulator."
    )
    from jaxflex import __version__

    parser.add_argument("--version", action="version", version=f"jaxflex {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(name).register(sub)
    for register in _plugin_registrars():
        register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        out = getattr(args, "out", None)
        if out is not None:  # every command's output folder, checked before any computation
            from jaxflex.io import check_output_dir

            check_output_dir(out)
        return int(args.func(args) or 0)
    except ValueError as exc:  # bad input: one clear line, no traceback
        print(f"jaxflex {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"jaxflex {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
