"""An interrupted Monte Carlo keeps the batches done and resumes to the numbers of an uninterrupted run."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np

import tuning.montecarlo.cli as mc_cli
from jaxflex.cli import main

# 19 samples and the nominal plant in 10 batches of 2, each a fraction of a second: the signal lands
# with most of them still to run.
N_BATCHES = 10


def _args(out, seed: int = 3, *extra: str) -> list[str]:
    return ["montecarlo", "--samples", "19", "--batch-size", "2", "--t-final", "2", "--seed", str(seed),
            "--no-progress", "--out", str(out), *extra]  # fmt: skip


def test_an_interrupted_monte_carlo_keeps_its_batches_and_resumes_to_the_uninterrupted_numbers(
    tmp_path, capsys, monkeypatch
):
    broken = tmp_path / "broken"
    proc = subprocess.Popen(
        [sys.executable, "-m", "jaxflex.cli", *_args(broken)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    first = broken / "partial" / "batch_000000.npz"
    give_up = time.monotonic() + 600  # (a guard against a hang, not a timing)
    while not first.exists() and proc.poll() is None and time.monotonic() < give_up:
        time.sleep(0.002)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "--resume" in err and "Traceback" not in err
    kept = sorted((broken / "partial").glob("batch_*.npz"))
    assert 1 <= len(kept) < N_BATCHES
    assert f"kept {len(kept)} of {N_BATCHES} batches" in err
    assert not (broken / "summary.json").exists()

    # (The numbers are what is compared: the in-process runs draw no plots.)
    for name in ("plot_histograms", "plot_scatter"):
        monkeypatch.setattr(mc_cli, name, lambda result, path: None)

    # A fresh run into that folder does not discard them, and a resume with other settings names what differs.
    assert main(_args(broken)) == 2
    assert "give --resume to continue it" in capsys.readouterr().err
    assert main(_args(broken, 4, "--resume")) == 2
    assert "samples.key (--seed)" in capsys.readouterr().err
    assert len(list((broken / "partial").glob("batch_*.npz"))) == len(kept)

    assert main(_args(broken, 3, "--resume")) == 0
    assert not (broken / "partial").exists()
    whole = tmp_path / "whole"
    assert main(_args(whole)) == 0
    capsys.readouterr()
    with np.load(broken / "samples.npz") as a, np.load(whole / "samples.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for key in a.files:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    resumed, uninterrupted = (json.loads((d / "summary.json").read_text()) for d in (broken, whole))
    for key in ("n_samples", "pass_rate", "failures", "stats", "sensitivity", "nominal"):
        assert resumed[key] == uninterrupted[key], key
    assert (broken / "samples.csv").read_text() == (whole / "samples.csv").read_text()


def test_resume_without_an_interrupted_study_is_refused(tmp_path, capsys):
    assert main(_args(tmp_path / "none", 3, "--resume")) == 2
    assert "--resume: no interrupted study in" in capsys.readouterr().err
