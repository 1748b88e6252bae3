"""Loss that rises with distance (``--path-loss``, :class:`coordinator.world.channel.PathLoss`):
the model against its formula, its draws against their probabilities, the emulator against
the in-process run, and the option's errors."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from scipy.stats import norm

from coordinator import cli
from coordinator.runs.inproc import run_gbp
from coordinator.runtime.launcher import run_emulator
from coordinator.world.channel import Channel, ChannelConfig, PathLoss
from tests.test_emulator import assert_same_estimates, config


def reference(d: float, m: PathLoss) -> float:
    """p(d) written out with math and scipy.stats: received power under the sensitivity."""
    excess = 10.0 * m.n * math.log10(max(d, m.d0) / m.d0) - m.margin
    return float(norm.cdf(excess / m.sigma)) if m.sigma > 0 else float(excess > 0)


@pytest.mark.parametrize(
    "m", [PathLoss(), PathLoss(n=2.0, sigma=6.0, margin=30.0, d0=0.5), PathLoss(sigma=0.0)]
)
def test_the_model_is_its_formula(m: PathLoss) -> None:
    d = np.sort(np.array([0.0, 0.3, 1.0, 2.0, 5.0, m.d50, 10.0, 40.0, 1e4]))
    got = m.loss(d)
    want = np.array([reference(x, m) for x in d])
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)
    if m.sigma > 0:
        assert m.loss(np.array([m.d50]))[0] == pytest.approx(0.5, abs=1e-12)
    assert np.all(np.diff(got) >= 0.0)  # never falls with distance


def test_the_draws_lose_what_the_model_says() -> None:
    """Two robots d apart, 250 steps x 30 iterations each way: the share of batches lost
    is p(d) within 4 binomial standard deviations, at four distances."""
    m = PathLoss(n=3.0, sigma=4.0, margin=20.0)
    for d in (2.0, 4.0, m.d50, 9.0):
        ch = Channel(ChannelConfig(seed=7, path_loss=m))
        ch.update(np.array([[0.0, 0.0, 0.0], [d, 0.0, 0.0]]))
        p = float(m.loss(np.array([d]))[0])
        snd, rcv = np.array([0, 1]), np.array([1, 0])
        lost = sum(
            int((~ch.delivered(snd, rcv, t, k)).sum()) for t in range(250) for k in range(30)
        )
        n = 250 * 30 * 2
        assert abs(lost / n - p) <= 4 * math.sqrt(p * (1 - p) / n) + 1e-12, (d, lost / n, p)


def test_it_comes_on_top_of_the_other_losses() -> None:
    m = PathLoss(sigma=3.0, margin=15.0)
    ch = Channel(ChannelConfig(loss=0.2, seed=1, path_loss=m))
    pos = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 8.0, 0.0]])
    ch.update(pos, robot_loss=np.array([0.0, 0.5, 0.0]))
    p = ch.loss_of(np.array([0, 0, 2]), np.array([1, 2, 0]))
    d = np.array([3.0, 8.0, 8.0])
    pd = m.loss(d)
    want = 1 - (1 - 0.2) * np.array([0.5, 1.0, 1.0]) * (1 - pd)
    np.testing.assert_allclose(p, want, rtol=1e-14)
    none = Channel(ChannelConfig(loss=0.2))
    none.update(pos)
    assert none.loss_of(np.array([0]), np.array([1])) == 0.2  # unchanged without it


def test_the_emulator_equals_the_in_process_run_with_path_loss(tmp_path) -> None:
    base = config(n=6, steps=4, iters=6, loss=0.1)
    m = PathLoss(n=3.0, sigma=4.0, margin=22.0)  # d50 = 5.4 m: some links lose most
    cfg = dataclasses.replace(base, channel=dataclasses.replace(base.channel, path_loss=m))
    ref = run_gbp(cfg)
    without = run_gbp(base)
    assert ref.final != without.final  # the model changed what was delivered
    res = run_emulator(cfg, tmp_path)
    assert_same_estimates(ref.estimates, tmp_path)
    assert res.final == ref.final


def test_spec_round_trips_and_bad_values_are_named() -> None:
    m = PathLoss.parse("n=2.5, sigma=3,margin=18")
    assert (m.n, m.sigma, m.margin, m.d0) == (2.5, 3.0, 18.0, 1.0)
    assert PathLoss.parse(m.spec()) == m
    for text, needle in (
        ("n=0", "path_loss.n: invalid value 0.0"),
        ("sigma=-1", "path_loss.sigma: invalid value -1.0"),
        ("d0=abc", "path_loss.d0: invalid value 'abc'"),
        ("exponent=3", "'exponent=3' is not one of n=, sigma=, margin=, d0="),
        ("margin=inf", "path_loss.margin: invalid value inf"),
    ):
        with pytest.raises(ValueError, match=needle.replace("(", r"\(")):
            PathLoss.parse(text)


def test_the_option_and_the_recorded_config(tmp_path, capsys) -> None:
    assert cli.main(["sim", "--robots", "2", "--steps", "1", "--path-loss", "sigma=-2"]) != 0
    assert "--path-loss: path_loss.sigma: invalid value -2.0" in capsys.readouterr().err
    out = tmp_path / "a"
    argv = ["sim", "--robots", "4", "--steps", "3", "--iters", "4", "--seed", "2"]
    assert cli.main([*argv, "--path-loss", "n=3,margin=18", "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["config"]["path_loss"] == "n=3,sigma=4,margin=18,d0=1"
    again = tmp_path / "b"  # the results file is a scenario file that reproduces the run
    assert cli.main(["sim", "--config", str(out / "results.json"), "--out", str(again)]) == 0
    assert json.loads((again / "results.json").read_text())["final"] == res["final"]
    plain = json.loads(
        (tmp_path / "c" / "results.json").read_text()
        if cli.main([*argv, "--out", str(tmp_path / "c")]) == 0
        else "{}"
    )
    assert "path_loss" not in plain["config"]  # runs without it record what they did
