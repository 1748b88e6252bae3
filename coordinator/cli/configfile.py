"""Scenario files: ``--config FILE`` of ``swarm sim``, ``run``, ``compose-run``, ``mrclam`` and
``coordinator``; the command line overrides the file (and, for ``swarm coordinator``, its
``SWARM_*`` variables do).

A file is a mapping of settings: YAML (``.yaml``, ``.yml``, anything else), TOML (``.toml``)
or JSON (``.json``). Its keys are

- the command's options by their long name (``robots``, ``comm_range`` or ``comm-range``),
  with the option's values and units (``partitions`` also as a list of lists);
- what a run's ``results.json`` records as its ``config``: ``RunConfig.to_dict()``
  (:data:`RECORDED_RUN`: ``gbp`` settings, ``rate_hz``, ``mode``, ``solver``) and, for
  ``swarm mrclam``, ``MrclamConfig.to_dict()`` with the keys its run adds
  (:data:`RECORDED_MRCLAM`). So a run's ``results.json``, or its ``config`` object alone, is
  itself a scenario file that reproduces the run.

Paths are taken as given, relative to the working directory, as on the command line. An
unknown key, a value of the wrong type, and a recorded setting that no option sets given
another value than its default are errors naming the key and the value.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tomllib
from pathlib import Path
from typing import Any

import yaml

from agent.gbp.settings import GBPSettings
from coordinator.cli.options import ConfigError

#: Recorded keys of a simulated-world run that are not option names: key -> option.
RECORDED_RUN = {"rate_hz": "rate", "mode": "mode", "solver": "solver", "gbp": None}
#: ``gbp`` settings -> the option that sets them (None: none does; only the default).
GBP_OPTIONS = {
    "seed": "seed",
    "calib": "calib",
    "robust": "robust",
    "iters_per_step": "iters",
    "dropout_internal": "dropout",
    "dropout_external": "dropout",
    "lambda_max": "lambda_max",
}
#: What a MR.CLAM run records beyond its settings: facts of the dataset (no effect).
MRCLAM_FACTS = ("robots", "steps", "subjects", "t0", "estimate_taken")
#: MR.CLAM settings no option sets: only their default may be given.
MRCLAM_FIXED = (
    "odom_sigma",
    "rb_sigma",
    "calib_noise_sigma",
    "marker_sigma",
    "start_sigma",
    "compensate",
)
RECORDED_MRCLAM = (*MRCLAM_FACTS, *MRCLAM_FIXED, "map_every", "map_lag", "gbp")


def read(path: Path) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """The file's settings (of a ``results.json``: its ``config``), and the results object
    when it is one."""
    where = f"--config {str(path)!r}"
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"{where}: cannot read it ({e.strerror or e})") from None
    suffix = path.suffix.lower()
    try:
        if suffix == ".toml":
            data: Any = tomllib.loads(text)
        elif suffix == ".json":
            data = json.loads(text)
        else:
            data = yaml.safe_load(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, yaml.YAMLError) as e:
        kind = {".toml": "TOML", ".json": "JSON"}.get(suffix, "YAML")
        raise ConfigError(f"{where}: not valid {kind}: {e}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping of settings, got {data!r:.60}")
    if isinstance(data.get("config"), dict):  # a run's results.json
        return data["config"], data
    return data, None


class Settings:
    """The option values (:attr:`values`, by ``dest``) a file gives a command; a value set
    twice differently is an error."""

    def __init__(self, parser: argparse.ArgumentParser, where: str) -> None:
        self.actions = {
            a.dest: a
            for a in parser._actions  # noqa: SLF001 - argparse has no public iterator
            if a.option_strings and a.dest not in ("help", "config", "version")
        }
        self.where = where
        self.values: dict[str, Any] = {}
        self.keys: dict[str, str] = {}

    def put(self, dest: str, value: Any, key: str) -> None:
        if dest in self.values and self.values[dest] != value:
            raise ConfigError(
                f"{self.where}: {key}: {value!r} contradicts {self.keys[dest]}: "
                f"{self.values[dest]!r} (both set --{dest.replace('_', '-')})"
            )
        self.values[dest] = value
        self.keys.setdefault(dest, key)

    def option(self, dest: str, value: Any, key: str) -> None:
        self.put(dest, convert(self.actions[dest], value, f"{self.where}: {key}"), key)

    def fixed(self, key: str, value: Any, default: Any) -> None:
        """A recorded setting no option of this command sets: only its default."""
        if not _same(value, default):
            raise ConfigError(
                f"{self.where}: {key}: {value!r}: no option of this command sets it (only "
                f"its default {default!r} can be given)"
            )

    def sources(self) -> dict[str, tuple[str, None, Any]]:
        """Each value named by the file and its key, for :func:`agent.envsettings.source`."""
        return {
            d: (f"{self.where}: {self.keys[d]}: {v!r}", None, v) for d, v in self.values.items()
        }

    def unknown(self, key: str, value: Any, known: list[str]) -> ConfigError:
        return ConfigError(
            f"{self.where}: unknown key {key!r} (value {value!r:.80}); known: "
            f"{', '.join(sorted(set(known)))}"
        )


def settings(
    command: str, parser: argparse.ArgumentParser, path: Path, notes: Any = sys.stderr
) -> Settings:
    """The option values that the scenario file at ``path`` gives ``command`` (whose parser
    is ``parser``); a note on ``notes`` when the file is a run's results whose faults a
    config does not carry."""
    data, results = read(path)
    s = Settings(parser, f"--config {str(path)!r}")
    recorded = list(RECORDED_MRCLAM if command == "mrclam" else RECORDED_RUN)
    for key, value in data.items():
        k = str(key).replace("-", "_")
        if k in s.actions:
            s.option(k, value, str(key))
        elif k == "gbp":
            _gbp(s, value, command)
        elif command == "mrclam" and k in recorded:
            _mrclam_recorded(s, k, value)
        elif command != "mrclam" and k in recorded:
            _run_recorded(s, k, value, command)
        else:
            raise s.unknown(str(key), value, [*s.actions, *recorded])
    if results is not None and results.get("faults") and notes is not None:
        print(
            f"swarm {command}: note: the run of {str(path)!r} had {len(results['faults'])} "
            "faults; a config does not carry them (give its schedule with --faults)",
            file=notes,
        )
    return s


def _run_recorded(s: Settings, k: str, value: Any, command: str) -> None:
    """``rate_hz``, ``mode``, ``solver`` of a simulated-world run's config."""
    option = RECORDED_RUN[k]
    if k == "mode" and "run_mode" in s.actions:  # swarm coordinator's --run-mode
        option = "run_mode"
    if option in s.actions:
        s.option(option, value, k)
    elif k == "rate_hz":
        return  # swarm sim runs in lockstep: the emulator's async rate has no effect
    elif k == "mode" and value != "lockstep":
        raise ConfigError(
            f"{s.where}: mode: {value!r}: swarm {command} runs in lockstep "
            "(the emulator's --mode async: swarm run)"
        )
    elif k == "solver" and value != "gbp":
        raise ConfigError(
            f"{s.where}: solver: {value!r}: swarm {command} runs GBP (--solver lm: swarm sim)"
        )


def _gbp(s: Settings, value: Any, command: str) -> None:
    """A recorded ``gbp`` mapping (GBPSettings) onto the options that set it."""
    if not isinstance(value, dict):
        raise ConfigError(f"{s.where}: gbp: expected a mapping of GBP settings, got {value!r}")
    fields = GBPSettings.model_fields
    for key, v in value.items():
        where = f"gbp.{key}"
        if key not in fields:
            raise s.unknown(where, v, [f"gbp.{f}" for f in fields])
        option = GBP_OPTIONS.get(key)
        if key == "lambda_max" and "paper_lambda" in s.actions:
            if v is None:  # the paper's rule, no cap
                s.put("paper_lambda", True, where)
                continue
            s.put("paper_lambda", False, where)
        if option is None or option not in s.actions:
            s.fixed(where, v, fields[key].default)
        else:
            s.option(option, v, where)


def _mrclam_recorded(s: Settings, k: str, value: Any) -> None:
    """The keys a MR.CLAM run's config holds beyond the options."""
    from coordinator.world.mrclam import MrclamConfig

    if k in MRCLAM_FACTS:
        return  # what the dataset gave that run; recomputed from the dataset
    if k in MRCLAM_FIXED:
        fields = {f.name: f for f in dataclasses.fields(MrclamConfig)}
        s.fixed(k, value, fields[k].default)
        return
    import inspect

    from coordinator.baselines.batch_map import run_map

    params = inspect.signature(run_map).parameters
    s.fixed(k, value, params["every" if k == "map_every" else "lag"].default)


def _same(value: Any, default: Any) -> bool:
    if isinstance(default, tuple | list):
        return isinstance(value, list | tuple) and list(value) == list(default)
    return (
        type(value) is type(default)
        and value == default
        or (isinstance(default, float) and _number(value) and float(value) == default)
    )


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def convert(action: argparse.Action, value: Any, where: str) -> Any:
    """``value`` from a file as the option of ``action`` would have it from the command
    line; ConfigError naming ``where`` and the value if it is not one."""

    def bad(what: str) -> ConfigError:
        return ConfigError(f"{where}: {value!r} is not {what}")

    if value is None:
        if action.default is None:
            return None
        raise bad("a value (null is only for settings whose default is none)")
    if isinstance(action, argparse.BooleanOptionalAction) or action.nargs == 0:
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if action.dest == "partitions" and isinstance(value, list):
        if not all(isinstance(g, list) and all(_int(r) for r in g) for g in value):
            raise bad("a list of groups of robot ids, e.g. [[0, 1, 2], [3, 4]]")
        return "|".join(",".join(str(r) for r in g) for g in value) or None
    if isinstance(action, argparse._AppendAction):  # noqa: SLF001 - e.g. --connect
        items = value if isinstance(value, list) else [value]
        return [convert_one(action, v, where) for v in items]
    out = convert_one(action, value, where)
    if action.choices is not None and out not in action.choices:
        raise bad(f"one of {', '.join(map(str, action.choices))}")
    return out


def convert_one(action: argparse.Action, value: Any, where: str) -> Any:
    kind = action.type
    if kind is int:
        if not _int(value):
            raise ConfigError(f"{where}: {value!r} is not an integer")
        return value
    if kind is float:
        if not _number(value):
            raise ConfigError(f"{where}: {value!r} is not a number")
        return float(value)
    if not isinstance(value, str):
        raise ConfigError(f"{where}: {value!r} is not a string")
    return kind(value) if callable(kind) else value


def _int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)
