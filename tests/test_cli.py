"""The command line: scenario files (``--config``; a run's results.json reproduces the run
bit for bit), the conventions (``--version``, every option's default and unit in its help,
no prefix matching, one unit for loss, ``SWARM_*`` read by the container entry points only,
optional dependencies checked at start, the LICENSE), each with its exit code and message."""

from __future__ import annotations

import argparse
import json
import re
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from coordinator import cli
from tests.test_mrclam import _make

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
TINY = ["--robots", "3", "--steps", "2", "--iters", "2"]


def results(out: Path) -> dict:
    return json.loads((out / "results.json").read_text())


def numbers(obj, where: str = ""):  # noqa: ANN201 - (path, value) of every leaf
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from numbers(v, f"{where}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from numbers(v, f"{where}[{i}]")
    else:
        yield where, obj


def assert_identical(a: dict, b: dict) -> None:
    """Every leaf of two results.json equal (floats bit for bit), but the wall times."""
    la = [(w, v) for w, v in numbers(a) if not w.endswith("wall_s")]
    lb = [(w, v) for w, v in numbers(b) if not w.endswith("wall_s")]
    assert [w for w, _ in la] == [w for w, _ in lb]
    for (w, x), (_, y) in zip(la, lb, strict=True):
        assert type(x) is type(y) and (x == y or x != x and y != y), f"{w}: {x!r} != {y!r}"
        if isinstance(x, float):
            assert np.float64(x).tobytes() == np.float64(y).tobytes(), w


def error(capsys, argv: list[str]) -> tuple[int, str]:
    """``swarm argv``'s exit code and stderr (argparse's own errors exit through SystemExit)."""
    try:
        code = cli.main(argv)
    except SystemExit as e:
        code = e.code
    return code, capsys.readouterr().err


# ----------------------------------------------------------------------------- --config


def test_sim_config_from_a_runs_results_is_bit_identical(tmp_path, monkeypatch, capsys) -> None:
    """`swarm sim --config runs/X/results.json` reproduces run X: every number of its
    results.json but the wall time, and the estimates, bit for bit."""
    from coordinator.cli import sim

    runs = []

    def keep(*args, **kwargs):  # noqa: ANN202
        res = run_gbp(*args, **kwargs)
        runs.append(res)
        return res

    run_gbp = sim.run_gbp
    monkeypatch.setattr(sim, "run_gbp", keep)
    argv = ["--robots", "4", "--steps", "3", "--iters", "4", "--seed", "5", "--no-robust"]
    argv += ["--comm-loss", "0.2", "--comm-range", "15", "--partitions", "0,1|2,3"]
    argv += ["--outliers", "0.1", "--sensor", "range-only", "--window", "3", "--dropout", "0.2"]
    argv += ["--lambda-max", "20", "--no-calib"]
    x, y = tmp_path / "x", tmp_path / "y"
    assert cli.main(["sim", *argv, "--out", str(x)]) == 0
    assert cli.main(["sim", "--config", str(x / "results.json"), "--out", str(y)]) == 0
    rx, ry = results(x), results(y)
    assert_identical(rx, ry)
    c = ry["config"]  # the settings came from the file, not the defaults
    assert (c["robots"], c["seed"], c["comm_loss"], c["partitions"]) == (
        4,
        5,
        0.2,
        [[0, 1], [2, 3]],
    )
    assert (c["sensor"], c["window"], c["gbp"]["calib"], c["gbp"]["lambda_max"]) == (
        "range-only",
        3,
        False,
        20.0,
    )
    ex, ey = runs[0].estimates, runs[1].estimates
    for name in ("T_WB", "T_BS", "t_BM"):
        a, b = getattr(ex, name), getattr(ey, name)
        assert a.shape == b.shape and a.tobytes() == b.tobytes(), name
    # and a run of other settings differs: the comparison can tell
    z = tmp_path / "z"
    assert (
        cli.main(["sim", "--config", str(x / "results.json"), "--seed", "6", "--out", str(z)]) == 0
    )
    assert results(z)["final"] != rx["final"]


def test_mrclam_config_from_a_runs_results_reproduces_it(tmp_path) -> None:
    folder = _make(tmp_path / "d")
    x, y = tmp_path / "x", tmp_path / "y"
    argv = ["--dataset", str(folder), "--window", "3", "--iters", "4", "--calib-noise"]
    argv += ["--dropout", "0.1", "--no-robust", "--seed", "2"]
    assert cli.main(["mrclam", *argv, "--out", str(x)]) == 0
    assert cli.main(["mrclam", "--config", str(x / "results.json"), "--out", str(y)]) == 0
    assert_identical(results(x), results(y))
    c = results(y)["config"]
    assert (c["calib_noise"], c["seed"], c["gbp"]["dropout_internal"]) == (True, 2, 0.1)


def test_config_files_yaml_and_toml_and_flags_override(tmp_path) -> None:
    y = tmp_path / "s.yaml"
    y.write_text(
        "robots: 3\nsteps: 2\niters: 2\ncomm-loss: 0.25\npartitions: [[0, 1], [2]]\n"
        "gbp: {robust: false, dropout_internal: 0.1, dropout_external: 0.1}\n"
    )
    t = tmp_path / "s.toml"
    t.write_text(
        'robots = 3\nsteps = 2\niters = 2\ncomm_loss = 0.25\npartitions = "0,1|2"\n'
        "robust = false\ndropout = 0.1\n"
    )
    for f in (y, t):
        assert cli.main(["sim", "--config", str(f), "--out", str(tmp_path / f.suffix)]) == 0
        c = results(tmp_path / f.suffix)["config"]
        assert (c["robots"], c["steps"], c["comm_loss"], c["partitions"]) == (
            3,
            2,
            0.25,
            [[0, 1], [2]],
        )
        assert (c["gbp"]["robust"], c["gbp"]["dropout_external"], c["gbp"]["iters_per_step"]) == (
            False,
            0.1,
            2,
        )
    out = tmp_path / "flags"
    assert cli.main(["sim", "--config", str(y), "--steps", "1", "--robust", "--out", str(out)]) == 0
    c = results(out)["config"]
    assert (c["robots"], c["gbp"]["robust"], c["steps"]) == (3, True, 1)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("colour: red\n", "unknown key 'colour' (value 'red'); known: "),
        ("robots: eight\n", "robots: 'eight' is not an integer"),
        ("robots: 0\n", "robots: 0 (--robots): invalid value 0"),
        ("calib: 'yes'\n", "calib: 'yes' is not true or false"),
        ("sensor: sonar\n", "sensor: 'sonar' is not one of range-bearing, range-only"),
        ("robots: null\n", "robots: None is not a value"),
        ("gbp: {dcs_phi: 5.0}\n", "gbp.dcs_phi: 5.0: no option of this command sets it (only "),
        ("gbp: {colour: 1}\n", "unknown key 'gbp.colour' (value 1)"),
        ("seed: 1\ngbp: {seed: 2}\n", "gbp.seed: 2 contradicts seed: 1"),
        ("gbp: {dropout_internal: 0.1, dropout_external: 0.2}\n", "gbp.dropout_external: 0.2"),
        ("mode: async\n", "mode: 'async': swarm sim runs in lockstep"),
        ("comm_loss: 30\n", "comm_loss: 30.0 (--comm-loss): invalid value 30.0: a loss is a "),
        ("[1, 2]\n", "expected a mapping of settings"),
        ("robots: [\n", "not valid YAML"),
    ],
)
def test_bad_config_names_the_key_and_value(tmp_path, capsys, text: str, message: str) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    code, err = error(capsys, ["sim", "--config", str(f), "--out", str(tmp_path / "o")])
    assert code == 2
    assert f"swarm: --config {str(f)!r}: {message}" in err, err
    assert "Traceback" not in err and not (tmp_path / "o").exists()


@pytest.mark.parametrize("command", ["sim", "run", "compose-run", "mrclam", "coordinator"])
def test_every_command_takes_a_config(tmp_path, capsys, command: str) -> None:
    """Each command reads the file before it starts anything: a bad key stops it, naming the
    key; a run's recorded keys that this command cannot honour too."""
    f = tmp_path / "c.yaml"
    f.write_text("window: 4\ncolour: red\n")
    code, err = error(capsys, [command, "--config", str(f)])
    assert code == 2 and "unknown key 'colour' (value 'red')" in err, err
    if command in ("run", "compose-run", "coordinator"):
        f.write_text("solver: lm\n")
        code, err = error(capsys, [command, "--config", str(f)])
        assert code == 2 and f"solver: 'lm': swarm {command} runs GBP" in err, err
    if command == "mrclam":
        f.write_text("odom_sigma: [1, 1, 1]\n")
        code, err = error(capsys, [command, "--config", str(f)])
        assert code == 2 and "odom_sigma: [1, 1, 1]: no option of this command sets it" in err


def test_coordinator_environment_overrides_its_config(tmp_path, capsys, monkeypatch) -> None:
    for k in [k for k in __import__("os").environ if k.startswith("SWARM_")]:
        monkeypatch.delenv(k)
    f = tmp_path / "c.yaml"
    f.write_text("robots: 0\n")
    code, err = error(capsys, ["coordinator", "--config", str(f)])
    assert code == 2 and f"--config {str(f)!r}: robots: 0 (--robots): invalid value 0" in err
    f.write_text("robots: 4\n")
    monkeypatch.setenv("SWARM_ROBOTS", "0")
    code, err = error(capsys, ["coordinator", "--config", str(f)])
    assert code == 2 and "SWARM_ROBOTS='0' (--robots): invalid value 0" in err, err


# ----------------------------------------------------------------------------- conventions


def test_version(capsys) -> None:
    from agent import node

    want = PYPROJECT["project"]["version"]
    for main in (cli.main, node.parse_args):
        with pytest.raises(SystemExit) as e:
            main(["--version"])
        assert e.value.code == 0
        assert capsys.readouterr().out.strip().endswith(f"(gbp-swarm) {want}")


def captured_parser(monkeypatch, fn) -> argparse.ArgumentParser:  # noqa: ANN001
    """The parser ``fn()`` builds and parses with (stopped there)."""
    from agent.envsettings import ArgumentParser

    got = []

    class Stop(Exception):
        pass

    def grab(self, *args, **kwargs):  # noqa: ANN202
        got.append(self)
        raise Stop

    monkeypatch.setattr(ArgumentParser, "parse_args", grab)
    with pytest.raises(Stop):
        fn()
    monkeypatch.undo()
    return got[0]


def every_parser(monkeypatch) -> dict[str, argparse.ArgumentParser]:
    from agent import node
    from coordinator.runtime import router

    _, commands = cli.parser()
    parsers = {f"swarm {name}": p for name, p in commands.items()}
    parsers["swarm-agent"] = captured_parser(monkeypatch, lambda: node.parse_args([]))
    parsers["router"] = captured_parser(monkeypatch, lambda: router.main([]))
    return parsers


def help_entries(p: argparse.ArgumentParser) -> dict[str, str]:
    """Each option's entry of the rendered ``--help``, by its first option string."""
    entries: dict[str, str] = {}
    current = None
    for line in p.format_help().splitlines():
        m = re.match(r"^  (-[-\w]+)", line)
        if m:
            current = m.group(1)
            entries[current] = line
        elif current and line.startswith("    "):
            entries[current] += " " + line.strip()
        else:
            current = None
    return {k: " ".join(v.split()) for k, v in entries.items()}


def test_every_option_shows_its_default_and_unit(monkeypatch) -> None:
    for name, p in every_parser(monkeypatch).items():
        entries = help_entries(p)
        for action in p._actions:  # noqa: SLF001
            if not action.option_strings or action.dest in ("help", "version"):
                continue
            entry = entries.get(action.option_strings[0], "")
            assert "(default" in entry, f"{name} {action.option_strings[0]}: {entry!r}"
            if action.type in (int, float):
                assert re.search(r"\[[^]]+\]", entry), f"{name} {action.option_strings[0]}: unit"


def test_no_prefix_matching(monkeypatch, capsys) -> None:
    """A prefix of a long option is an error on every parser, not that option."""
    for name, p in every_parser(monkeypatch).items():
        longs = [s for a in p._actions for s in a.option_strings if s.startswith("--")]  # noqa: SLF001
        option = next(s for s in longs if len(s) > 5 and not any(o == s[:-1] for o in longs))
        positionals = [a for a in p._actions if not a.option_strings]  # noqa: SLF001
        with pytest.raises(SystemExit) as e:  # --confi=1 is not --config=1
            p.parse_args(["x"] * len(positionals) + [option[:-1] + "=1"])
        assert e.value.code == 2, name
        assert f"unrecognized arguments: {option[:-1]}=1" in capsys.readouterr().err, name
    code, err = error(capsys, ["sim", "--robot", "8"])
    assert code == 2 and "unrecognized arguments: --robot 8" in err


def test_swarm_help_is_clean_and_hides_the_coordinator(capsys) -> None:
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "``" not in out and ":mod:" not in out  # no raw docstring
    assert out.splitlines()[2].startswith("gbp-swarm: distributed multi-robot localisation")
    commands = re.search(r"COMMAND\n(.*?)\n\n", out, re.S).group(1)
    listed = re.findall(r"^    (\S+)", commands, re.M)
    assert listed == ["sim", "run", "mrclam", "compose-run", "fault", "logs"]
    with pytest.raises(SystemExit) as e:  # still there
        cli.main(["coordinator", "--help"])
    assert e.value.code == 0 and "usage: swarm coordinator" in capsys.readouterr().out


def test_one_unit_for_loss(capsys, monkeypatch) -> None:
    """Every loss is a fraction 0..1; a percentage is refused, naming the option and value."""
    code, err = error(capsys, ["sim", "--comm-loss", "30"])
    assert code == 2
    assert "swarm: --comm-loss: invalid value 30.0: a loss is a fraction 0..1 (30 % is 0.3)" in err
    code, err = error(capsys, ["fault", "loss", "30", "--connect", "tcp/127.0.0.1:9"])
    assert code == 2 and "VALUE: '30': loss: must be a fraction 0..1, got 30.0 (30 % is 0.3)" in err
    code, err = error(capsys, ["fault", "loss", "30%", "--connect", "tcp/127.0.0.1:9"])
    assert code == 2 and "'30%': a loss is a fraction 0..1, not a percentage" in err
    for k in [k for k in __import__("os").environ if k.startswith("SWARM_")]:
        monkeypatch.delenv(k)
    monkeypatch.setenv("SWARM_COMM_LOSS", "50")
    code, err = error(capsys, ["coordinator"])
    assert code == 2
    assert "SWARM_COMM_LOSS='50' (--comm-loss): invalid value 50.0: a loss is a fraction" in err


def test_swarm_variables_are_read_by_the_container_entry_points_only(
    tmp_path, capsys, monkeypatch
) -> None:
    for k in [k for k in __import__("os").environ if k.startswith("SWARM_")]:
        monkeypatch.delenv(k)
    monkeypatch.setenv("SWARM_COLOUR", "red")
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    capsys.readouterr()
    code, err = error(capsys, ["coordinator"])
    assert code == 2 and "swarm: SWARM_COLOUR='red': unknown setting" in err
    monkeypatch.delenv("SWARM_COLOUR")
    monkeypatch.setenv("SWARM_ROBOTS", "8")
    assert (
        cli.main(["sim", "--robots", "2", "--steps", "1", "--iters", "1", "--out", str(tmp_path)])
        == 0
    )
    assert "swarm sim: not read: SWARM_ROBOTS (SWARM_* variables set only the container" in (
        capsys.readouterr().err
    )
    assert results(tmp_path)["config"]["robots"] == 2


def test_missing_optional_dependencies_name_the_install_command(
    tmp_path, capsys, monkeypatch
) -> None:
    monkeypatch.setitem(sys.modules, "gtsam", None)  # as if not installed
    code, err = error(capsys, ["sim", "--solver", "lm", *TINY, "--out", str(tmp_path / "lm")])
    assert code == 2 and "Traceback" not in err
    assert "swarm sim --solver lm needs gtsam, which is not installed: " in err
    assert "pip install 'gbp-swarm[lm]'" in err and not (tmp_path / "lm").exists()
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    code, err = error(capsys, ["mrclam", "--dataset", str(tmp_path)])
    assert (
        code == 2
        and "needs matplotlib, which is not installed: pip install 'gbp-swarm[viz]'" in err
    )
    from experiments import table1

    with pytest.raises(SystemExit) as e:
        table1.main(["--quick", "--out", str(tmp_path / "t1")])
    assert e.value.code == 2
    assert "needs matplotlib, which is not installed: pip install 'gbp-swarm[viz]'" in (
        capsys.readouterr().err
    )


#: pyproject's distribution names -> the module each provides
MODULES = {"rerun-sdk": "rerun", "mcap-ros2-support": "mcap_ros2"}


def test_the_extras_checked_are_pyprojects() -> None:
    from coordinator.cli.extras import EXTRAS

    def name(req: str) -> str:
        return re.match(r"[A-Za-z0-9._-]+", req).group(0).lower()

    extras = PYPROJECT["project"]["optional-dependencies"]
    want = {
        extra: tuple(MODULES.get(name(r), name(r).replace("-", "_")) for r in reqs)
        for extra, reqs in extras.items()
        if extra != "dev"
    }
    assert want == EXTRAS


def test_license_is_the_mit_license_pyproject_names() -> None:
    assert PYPROJECT["project"]["license"] == "MIT"
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License\n")
    assert "Permission is hereby granted, free of charge" in text
