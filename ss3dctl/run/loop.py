"""``ss3dctl loop``: the SS3D++ loop from the installed package, with one config file.

make stays the engine: the make rules ship inside the package (``ss3dctl/pipelines``, the checkout's
``pipelines/``), and :func:`run_loop` runs them as ``make -f <packaged loop.mk> TARGET VAR=value ...``
with every setting resolved. A setting's value comes, from the last that gives it: its default
(:mod:`ss3dctl.run.settings`), the preset's, the config file's (TOML; YAML with PyYAML), ``--set``.
Bad input is one ConfigError line naming the key, before anything runs: an unknown key, a value of
the wrong type, one setting given twice in one source with two values, a dataset folder that does not
exist (data is synthesised only for ``synth:N``).

The run folder keeps the resolved config (``RUN/config.toml``, or ``STREAM_RUN/config.toml`` for the
stream). A later call whose settings differ from the recorded ones is refused, with the keys that
differ: a run's steps never mix settings. What only says where a run runs (workers, executor, Ray
address, device) may change between calls.
"""

from __future__ import annotations

import math
import os
import re
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

from ss3dctl.errors import ConfigError, InputError, SS3DError
from ss3dctl.run.settings import BY_KEY, GROUPS, PRESETS, SETTINGS, InRun, coerce, defaults, lookup, make_text, source_modules, synth_count

RECORD = "config.toml"
TARGETS = ("rounds", "pretrain-round", "curate", "report", "stream")  # and round-N
EXAMPLES = ("smoke", "demo", "kitti", "av2")
# Settings the stream target's `ss3dctl stream` passes on to the rounds it runs (the rest it sets itself
# or are its own options).
STREAM_RESERVED = ("run", "sparse", "data", "val", "rounds")


def pipelines_dir() -> Path:
    """The loop's make rules: ``ss3dctl/pipelines`` (in the installed package; a link to the
    checkout's ``pipelines/`` in a checkout)."""
    here = Path(__file__).resolve().parents[1]
    for folder in (here / "pipelines", here.parent / "pipelines"):
        if (folder / "loop.mk").is_file():
            return folder
    raise ConfigError(f"{here}: the loop's make rules (pipelines/loop.mk) are missing from this installation")


def example_path(name: str) -> Path:
    return pipelines_dir() / "examples" / f"{name}.toml"


# ------------------------------------------------------------------ reading


def _duplicate_keys(text: str) -> list[str]:
    """Keys given twice at the top of a TOML file (tomllib's own error does not name the key)."""
    seen, twice = set(), []
    for line in text.splitlines():
        if line.lstrip().startswith("["):
            break
        m = re.match(r"\s*([A-Za-z0-9_-]+)\s*=", line)
        if m:
            if m.group(1) in seen:
                twice.append(m.group(1))
            seen.add(m.group(1))
    return twice


def read_config_file(path: Path) -> dict:
    """A config file's top-level mapping (TOML, or YAML with PyYAML); one line when it cannot be read."""
    from ss3dctl.errors import read_text_file

    path = Path(path)
    text = read_text_file(path, f"config file (or an example: {', '.join(EXAMPLES)})")
    if path.suffix.lower() in (".yaml", ".yml"):
        data = _read_yaml(path, text)
    else:
        import tomllib

        twice = _duplicate_keys(text)
        if twice:
            raise ConfigError(f"{path}: {twice[0]} is given twice")
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise InputError(f"{path}: not a TOML file ({exc})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected key = value settings, got {type(data).__name__}")
    for key, value in data.items():
        if isinstance(value, (dict, list)):
            raise ConfigError(f"{path}: {key}: settings are plain values at the top of the file (no tables or lists)")
    return data


def _read_yaml(path: Path, text: str) -> dict:
    try:
        import yaml
    except ImportError:
        raise ConfigError(f"{path}: reading YAML needs PyYAML (pip install pyyaml), or write the config as TOML") from None

    class Loader(yaml.SafeLoader):
        def construct_mapping(self, node, deep=False):
            keys = [self.construct_object(k, deep=deep) for k, _ in node.value]
            twice = sorted({str(k) for k in keys if keys.count(k) > 1})
            if twice:
                raise ConfigError(f"{path}: {twice[0]} is given twice")
            return super().construct_mapping(node, deep=deep)

    try:
        return yaml.load(text, Loader=Loader) or {}
    except yaml.YAMLError as exc:
        raise InputError(f"{path}: not a YAML file ({str(exc).splitlines()[0]})") from None


def parse_set(pairs) -> dict[str, str]:
    """``KEY=VALUE`` texts (``--set``) -> {key as given: value}; a pair without '=' is one line."""
    out = []
    for pair in pairs:
        key, sep, value = str(pair).partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set '{pair}': expected KEY=VALUE, e.g. --set rounds=3")
        out.append((key.strip(), value))
    return out


# ------------------------------------------------------------------ resolving


@dataclass
class Resolved:
    """Every setting's value, and which source gave each one not left at its (preset's) default."""

    values: dict[str, object]
    explicit: dict[str, str] = field(default_factory=dict)  # key -> the source that set it

    @property
    def preset(self) -> str:
        return self.values["preset"]

    def value(self, key: str):
        value = self.values[key]
        return str(Path(self.values["run"]) / value.name) if isinstance(value, InRun) else value

    def absolute(self) -> dict[str, object]:
        """The values with every folder absolute (what the run records and make is given)."""
        out = {}
        for s in SETTINGS:
            value = self.value(s.key)
            if (s.path or (s.dataset and synth_count(value) is None)) and value:
                value = os.path.abspath(value)
            out[s.key] = value
        return out

    def make_vars(self) -> dict[str, str]:
        return {BY_KEY[k].var: make_text(v) for k, v in self.absolute().items()}


def _layer(source: str, items) -> dict[str, object]:
    """One source's settings by key; the same setting twice with two values is one line."""
    out, given = {}, {}
    for name, raw in items:
        setting = lookup(name, source)
        value = coerce(setting, raw, source)
        if setting.key in out and out[setting.key] != value:
            raise ConfigError(f"{source}: {setting.key} is given twice, as {given[setting.key]!r} and {name!r} ({out[setting.key]!r} and {value!r})")
        out[setting.key], given[setting.key] = value, name
    return out


def resolve(config: Path | None = None, sets=(), data: dict | None = None, source: str = "settings") -> Resolved:
    """Defaults <- preset <- ``config`` (a file; or ``data``, a mapping from ``source``) <- ``sets`` (KEY=VALUE texts)."""
    layers = []
    if config is not None:
        layers.append((str(config), _layer(str(config), read_config_file(config).items())))
    if data:
        layers.append((source, _layer(source, data.items())))
    if sets:
        layers.append(("--set", _layer("--set", parse_set(sets))))
    explicit, chosen = {}, {}
    for source, layer in layers:
        for key, value in layer.items():
            chosen[key], explicit[key] = value, source
    values = {**defaults(chosen.get("preset", "default")), **chosen}
    for key in ("sparse", "synth_dir"):  # empty: inside the run folder
        if values[key] == "":
            values[key] = BY_KEY[key].default
    return Resolved(values, explicit)


def check_inputs(resolved: Resolved, target: str) -> None:
    """A dataset folder a target reads must hold a dataset: data is synthesised only for synth:N."""
    if target == "report":
        return
    keys = ("val",) if target == "stream" else ("data", "val")
    for key in keys:
        value = resolved.value(key)
        if synth_count(value) is None and not (Path(value) / "manifest.json").is_file():
            raise ConfigError(f"{key}: {value}: no dataset there (no manifest.json); give a dataset folder, or synth:N for N synthetic scenes")


def check_target(target: str) -> str:
    if target in TARGETS or re.fullmatch(r"round-[1-9]\d*", target):
        return target
    raise ConfigError(f"--target {target!r}: expected one of {', '.join(TARGETS[:2])}, round-N, {', '.join(TARGETS[2:])}")


# ------------------------------------------------------------------ the run's record


def record_folder(resolved: Resolved, target: str) -> Path:
    return Path(resolved.value("stream_run" if target == "stream" else "run"))


def compared_keys(target: str) -> list[str]:
    """The settings a call must agree on with the run's record: all that change what is computed,
    the stream's own only for the stream (the folder itself is where the record lives)."""
    return [s.key for s in SETTINGS if not s.runtime and s.key not in ("run", "stream_run") and (target == "stream" or s.group != "stream")]


def differences(resolved: Resolved, record: Path, target: str) -> list[str]:
    """The keys whose value differs from ``record``'s (a setting the record lacks: its default then)."""
    held = resolve(data=read_config_file(record), source=str(record)).absolute()
    now = resolved.absolute()
    return [k for k in compared_keys(target) if held[k] != now[k]]


def check_record(resolved: Resolved, target: str) -> None:
    """Refuse a call whose settings differ from the run's recorded ones, or a run folder made
    without ``ss3dctl loop`` (its settings are unknown)."""
    if target == "report":
        return
    folder = record_folder(resolved, target)
    record = folder / RECORD
    if record.is_file():
        diff = differences(resolved, record, target)
        if diff:
            raise ConfigError(f"{folder}: made with other settings ({record}): {', '.join(diff)} differ; use another run folder, "
                              "or the recorded settings")
    elif folder.is_dir() and any(folder.iterdir()):
        raise ConfigError(f"{folder}: holds files but no {RECORD} (not made by ss3dctl loop), so its settings are unknown; use another folder")


def write_record(resolved: Resolved, target: str) -> Path:
    from ss3dctl.engine.shards import atomic_write_bytes

    folder = record_folder(resolved, target)
    folder.mkdir(parents=True, exist_ok=True)
    head = ("# The settings this run folder was made with (ss3dctl loop). A call with other settings is refused;\n"
            "# `ss3dctl loop THIS_FILE` continues the run.\n")
    atomic_write_bytes(folder / RECORD, (head + format_toml(Resolved(resolved.absolute(), resolved.explicit), notes=False)).encode())
    return folder / RECORD


# ------------------------------------------------------------------ formats


def toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return ("inf" if value > 0 else "-inf") if math.isinf(value) else repr(value)
    if isinstance(value, int):
        return str(value)
    return '"' + str(value).replace("\\", "\\\\").replace('"', '\\"') + '"'


def format_toml(resolved: Resolved, notes: bool = True) -> str:
    """The resolved settings as a TOML config, grouped, each with its help (and where it comes from)."""
    base = defaults("default")
    lines = []
    for group in GROUPS:
        lines.append(f"\n# ---- {group}")
        for s in (s for s in SETTINGS if s.group == group):
            value = resolved.values[s.key]
            shown = f'"{make_text(value).replace("$(RUN)", resolved.values["run"])}"' if isinstance(value, InRun) else toml_value(value)
            lines.append(f"{s.key} = {shown}")
            if notes:
                default = base[s.key]
                default = make_text(default).replace("$(RUN)", "RUN") if isinstance(default, InRun) else toml_value(default)
                where = resolved.explicit.get(s.key) or (f"the {resolved.preset} preset" if s.key in PRESETS[resolved.preset] else "")
                lines[-1] = f"{lines[-1]:40s} # {s.help} [make {s.var}; default {default}{'; from ' + Path(where).name if where else ''}]"
    return "\n".join(lines).lstrip("\n") + "\n"


def _make_value(value) -> str:
    """A value as make reads it on the right of ``?=``: ``$`` and ``#`` escaped, but a folder inside
    the run stays a reference to RUN."""
    return make_text(value) if isinstance(value, InRun) else make_text(value).replace("$", "$$").replace("#", "\\#")


def format_make(resolved: Resolved) -> str:
    """The settings as make assignments, in the order they are resolved: what the config or --set
    gives, then each preset's values (``ifeq ($(PRESET),...)``), then the defaults, all ``?=``, so
    a make command-line or environment value still wins. Then checks of the choices and switches,
    the list of settings the stream passes on, and the modules all this was read from."""
    out = ["# The loop's settings, generated by `ss3dctl loop --print-config --format make` from ss3dctl/run/settings.py.",
           "# Do not edit: change the settings module (or the library config a default is read from).",
           f"PRESET ?= {resolved.preset}"]
    out += [f"{BY_KEY[k].var} ?= {_make_value(resolved.values[k])}" for k in resolved.explicit if k != "preset"]
    for name, values in PRESETS.items():
        if values:
            out += [f"ifeq ($(PRESET),{name})"] + [f"{BY_KEY[k].var} ?= {_make_value(v)}" for k, v in values.items()] + ["endif"]
    out += [f"{s.var} ?= {_make_value(s.default_value())}" for s in SETTINGS if s.key != "preset"]
    out.append(f"$(if $(filter $(PRESET),{' '.join(PRESETS)}),,$(error PRESET must be one of {', '.join(PRESETS)}, not '$(PRESET)'))")
    for s in SETTINGS:
        allowed = ("0", "1") if s.type is bool else s.choice_values()
        if allowed and s.key != "preset":
            out.append(f"$(if $(filter $({s.var}),{' '.join(allowed)}),,$(error {s.var} must be one of {', '.join(allowed)}, not '$({s.var})'))")
    out.append("LOOP_STREAM_SETTINGS := " + " ".join(stream_vars()))
    files = [m.replace(".", "/") + ".py" for m in sorted({*source_modules(), __name__})]
    out.append("LOOP_SETTINGS_SOURCES := " + " ".join(files))
    return "\n".join(out) + "\n"


def stream_vars() -> list[str]:
    """The make variables `make stream` hands `ss3dctl stream` for its rounds."""
    return [s.var for s in SETTINGS if s.group != "stream" and s.key not in STREAM_RESERVED + ("synth_dir",)]


def format_make_args(resolved: Resolved) -> str:
    """What the config and --set give, as shell-quoted make command-line assignments."""
    return " ".join(shlex.quote(f"{BY_KEY[k].var}={make_text(resolved.values[k])}") for k in resolved.explicit)


FORMATS = {"toml": format_toml, "make": format_make, "make-args": format_make_args}


def config_path(name: str | None) -> Path | None:
    """CONFIG as given: a file, or the name of an example shipped with the package."""
    if name is None:
        return None
    if not Path(name).exists() and name in EXAMPLES:
        return example_path(name)
    return Path(name)


# ------------------------------------------------------------------ running


def make_command(resolved: Resolved, target: str, dry_run: bool = False) -> list[str]:
    folder = pipelines_dir()
    variables = {**resolved.make_vars(), "PYTHON": sys.executable, "LOOP_STREAM_SETTINGS": " ".join(stream_vars())}
    return (["make", "--no-print-directory", "-f", str(folder / "loop.mk"), "-f", str(folder / "stream.mk")] + (["-n"] if dry_run else [])
            + [target] + [f"{k}={v.replace('$', '$$')}" for k, v in variables.items()])


def make_env() -> dict[str, str]:
    """This environment without an outer make's variables: the make run here gets every setting itself."""
    return {k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MFLAGS", "MAKELEVEL", "MAKEOVERRIDES", "MAKEFILES")}


def run_loop(config: Path | None, sets=(), target: str = "rounds", dry_run: bool = False) -> list[str]:
    """Check everything, record the settings in the run folder, run make; returns the make command."""
    check_target(target)
    resolved = resolve(config, sets)
    check_inputs(resolved, target)
    check_record(resolved, target)
    if shutil.which("make") is None:
        raise ConfigError("the loop runs through make, and `make` is not on PATH (apt-get install make)")
    command = make_command(resolved, target, dry_run)
    if not dry_run and target != "report":
        write_record(resolved, target)
    proc = subprocess.run(command, env=make_env())
    if proc.returncode != 0:
        raise SS3DError(f"make {target} failed (exit {proc.returncode}); the step's own error is above")
    return command
