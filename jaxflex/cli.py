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
import contextlib
import importlib
import json
import signal
import sys
import threading

import numpy as np

# The core's own subcommands, listed first by --help.
SUBCOMMAND_MODULES = ["jaxflex.cli", "jaxflex.reproduce"]
# Commands run as the program keep compiled programs on disk (jaxflex._compile_cache), except
# these: their compile times and memory are what they measure.
UNCACHED_COMMANDS = ("bench", "robust-memory")
# Entry point group through which other packages register theirs.
ENTRY_POINT_GROUP = "jaxflex.commands"


def _plugin_registrars() -> list:
    """``register`` functions of the installed ``jaxflex.commands`` entry points, by name."""
    from importlib.metadata import entry_points

    return [ep.load() for ep in sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda ep: ep.name)]


def _model_report(rig) -> dict:
    import jaxflex as jf

    params = rig.params
    model = rig.model()

    def mat(a):
        return np.asarray(a).tolist()

    report = {
        "n_elements": rig.n_elements,
        "n_modes": rig.n_modes,
        "n_patches": rig.n_patches,
        "pzt_cross_stiffness": rig.pzt_cross_stiffness,
        "plant": rig.to_table(),
        "omega_rad_s": mat(model.omega),
        "freq_hz": mat(np.asarray(model.omega) / (2 * np.pi)),
        "phi_tip": mat(model.phi_tip),
        "t_b_m": float(params.t_b),
        "M": mat(model.M),
        "K": mat(model.K),
        "Kp": mat(model.Kp),
        "H": mat(model.H),
        "f": mat(model.f),
    }
    if rig.n_patches == rig.n_modes:  # the paper's full decoupling needs a square D
        try:
            dec = jf.decouple(model)
        except jf.DecouplingError as exc:  # a valid rig (a bimorph, say) that only the decoupled SMC cannot use
            report["decoupling_error"] = str(exc)
        else:
            report.update(relative_degree=list(dec.relative_degree), F=mat(dec.F), G=mat(dec.G))
    return report


def _rig_from_args(args: argparse.Namespace):
    """The rig of ``jaxflex model``: the ``[plant]`` table of --config, else the default preset."""
    import jaxflex as jf

    if args.config is None:
        n_modes = 2 if args.n_modes is None else args.n_modes
        n_elements = 40 if args.n_elements is None else args.n_elements
        lo, hi = max(4, 2 * n_modes), jf.plant.MAX_ELEMENTS
        if not lo <= n_elements <= hi:
            raise ValueError(f"--n-elements must lie in [{lo}, {hi}] for {n_modes} modes, got {n_elements}")
        rig = jf.Rig.paper(n_modes, n_elements)
        if args.diagonal_pzt_stiffness:
            rig = jf.Rig(rig.params, rig.n_elements, False)
        return rig, f"default preset, {rig.n_elements} elements, {rig.n_modes} modes"
    given = [f"--{n.replace('_', '-')}" for n in ("n_elements", "n_modes") if getattr(args, n) is not None]
    if args.diagonal_pzt_stiffness:
        given.append("--diagonal-pzt-stiffness")
    if given:
        raise ValueError(
            f"{given[0]} with --config: set it in the file's [plant] table (n_elements, n_modes, pzt_cross_stiffness)"
        )
    rig = jf.Rig.from_toml(args.config, allow_missing=True)
    _note_other_tables(args.config)
    return rig, f"rig of {args.config}, {rig.n_elements} elements, {rig.n_modes} modes, {rig.n_patches} patches"


def _note_other_tables(path: str) -> None:
    """One line on stderr when the file holds tables besides [plant]: ``jaxflex model`` reads the rig
    only, so a misspelt [tuner] or [problem] is not caught here (``jaxflex tune`` checks them all)."""
    import tomllib

    from jaxflex import io

    # Rig.from_toml has read and validated it already (read again the same bounded way: a regular file)
    others = sorted(k for k in tomllib.loads(io.read_text(path, f"rig file {path}")) if k != "plant")
    if others:
        tables = ", ".join(f"[{k}]" for k in others)
        print(
            f"jaxflex model: note: reads only [plant] of {path}; {tables} not checked here (jaxflex tune checks them)",
            file=sys.stderr,
        )


def _print_matrix(name: str, unit: str, a) -> None:
    a = np.asarray(a)
    print(f"{name} [{unit}]")
    for row in a:
        print("  " + "  ".join(f"{v: .5e}" for v in row))


def _run_model(args: argparse.Namespace) -> int:
    rig, label = _rig_from_args(args)
    if args.plot is not None:
        from jaxflex.io import check_output_dir

        check_output_dir(args.plot, "--plot")
    report = _model_report(rig)
    if args.plot is not None:
        import jaxflex as jf

        name = "the default preset" if args.config is None else str(args.config)
        paths = jf.plots.plot_model(rig.model(), rig.params, args.plot, name=name)
        print(f"wrote {', '.join(str(p) for p in paths)}", file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"jaxflex model: {label}")
    print(f"beam thickness t_b = {report['t_b_m'] * 1e3:.3f} mm")
    for i, (w, fz, tip) in enumerate(zip(report["omega_rad_s"], report["freq_hz"], report["phi_tip"]), 1):
        print(f"mode {i}: omega = {w:10.4f} rad/s  ({fz:8.4f} Hz), phi(L) = {tip:.6f}")
    print("q = [theta, a_1, ...]; x = [q, q']; u = [u_m, u_p^1, ...]")
    _print_matrix("M", "kg m^2 | kg m | kg", report["M"])
    _print_matrix("K (beam)", "N/m on the modal block", report["K"])
    _print_matrix("Kp (PZT)", "N/m", report["Kp"])
    _print_matrix("H", "N m s | N s/m", report["H"])
    _print_matrix("f", "N m/V | N/V", report["f"])
    if "F" in report:
        print(f"relative degrees: {report['relative_degree']}")
        _print_matrix("F = -D^-1 C A^2", "V per state unit", report["F"])
        _print_matrix("G = D^-1", "V s^2/m", report["G"])
    elif "decoupling_error" in report:
        print(f"no full decoupling (the decoupled SMC cannot run on this rig): {report['decoupling_error']}")
    else:
        print(f"no full decoupling: {rig.n_patches} patches for {rig.n_modes} modes (it needs one per mode)")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "model",
        help="print the frequencies, matrices and decoupling gains of a rig (default: the paper's); --plot draws it",
    )
    p.add_argument("--config", help="TOML file whose [plant] table is the rig (README: Modelling your own rig)")
    p.add_argument("--n-elements", type=int, default=None, help="beam elements (default 40; not with --config)")
    p.add_argument(
        "--n-modes", type=int, default=None, choices=(1, 2, 3, 4), help="flexible modes (default 2; not with --config)"
    )
    p.add_argument(
        "--diagonal-pzt-stiffness", action="store_true", help="keep only the diagonal of Kp (the paper's assumption)"
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of tables")
    p.add_argument("--plot", metavar="DIR", help="write mode_shapes.png, poles.png and bode.png to DIR")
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


class Terminated(KeyboardInterrupt):
    """SIGTERM (what ``kill``, ``timeout``, systemd and Slurm send), raised where the program runs.

    A subclass of ``KeyboardInterrupt``, so every command ends on it as on Ctrl-C: a tune writes its
    final checkpoint, a Monte Carlo keeps the batches done. The program then exits with 143 (128 + 15).
    """


def _raise_terminated(signum, frame):
    raise Terminated


def _quiet_stdout() -> None:
    """Point stdout at /dev/null, so that the interpreter's last flush of a closed pipe stays silent."""
    import os

    with contextlib.suppress(OSError, ValueError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        out = getattr(args, "out", None)
        hold = contextlib.nullcontext()
        if out is not None:  # every command's output folder, checked before any computation
            from jaxflex.io import check_output_dir, lock_output_dir

            check_output_dir(out)
            hold = lock_output_dir(out)  # one run at a time writes into it (a second is refused, exit 2)
        if argv is None and args.command not in UNCACHED_COMMANDS:
            from jaxflex import _compile_cache

            _compile_cache.enable()  # compiled programs on disk for the next run (README, "Speed on the CPU")
        with hold:
            rc = int(args.func(args) or 0)
        sys.stdout.flush()  # a full disk or a closed pipe is reported here, not by the interpreter's exit
        return rc
    except ValueError as exc:  # bad input: one clear line, no traceback
        print(f"jaxflex {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `jaxflex model --json | head`: the reader has gone; end quietly, the Unix way
        _quiet_stdout()
        return 141  # 128 + SIGPIPE
    except OSError as exc:  # a file that cannot be written or read (a full disk, /dev/full, a name too long)
        where = exc.filename if exc.filename else "standard output"
        print(f"jaxflex {args.command}: error: {where}: {exc.strerror or exc}", file=sys.stderr)
        _quiet_stdout()
        return 1
    except KeyboardInterrupt as exc:  # the command wrote what it keeps (tune: its checkpoint) on the way out
        terminated = isinstance(exc, Terminated)
        rc = 143 if terminated else 130
        print(f"jaxflex {args.command}: {'terminated (SIGTERM)' if terminated else 'interrupted'}", file=sys.stderr)
        if argv is None:
            # Run as the program (console script, python -m): leave at once. A Ctrl-C that lands
            # while XLA compiles returns here with the compilation still running on its own
            # thread, and tearing the interpreter down under it segfaults (exit 139).
            import os

            with contextlib.suppress(OSError, ValueError):
                sys.stdout.flush()
            sys.stderr.flush()
            os._exit(rc)
        return rc
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
