"""What the command-line tests share: run ``jaxflex`` in process, the environment of a subprocess."""

from __future__ import annotations

import os
import pathlib

from jaxflex.cli import main

REPO = pathlib.Path(__file__).resolve().parents[1]


def run_cli(capsys, argv) -> tuple[int, str, str]:
    """``main(argv)``: its exit code (argparse's SystemExit included), stdout and stderr."""
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as exc:
        rc = exc.code
    out, err = capsys.readouterr()
    return rc, out, err


def last_line(err: str) -> str:
    """The last non-blank line of ``err`` (a refusal's one line)."""
    return [ln for ln in err.strip().splitlines() if ln.strip()][-1]


def subprocess_env(**extra: str) -> dict:
    """The environment of a ``python -m jaxflex`` subprocess: unbuffered, Agg, this checkout first on the path."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "MPLBACKEND": "Agg", **extra}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    return env
