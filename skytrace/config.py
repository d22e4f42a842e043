"""One TOML file for a whole run: experts, fusion, spline, refinement, classifier, chat,
acquisition and the corpus runner (``--config FILE``; flags given on the command line win).

    [label]                          # skytrace.run.label.LabelConfig
    experts = ["motion", "sky-contrast", "tracker"]
    drone_class = "dji-mavic-3"
    intrinsics = [1400, 1400, 960, 540]   # or "camera.json"
    [label.fusion]                   # iou_threshold, min_support, min_match_px, average_carried_sizes
    [label.spline]                   # knot_spacing_frames, ...
    [label.refine]                   # method, observation, camera_pitch_deg, gamma_q_z, ...
    [label.classify]                 # classifier, sample_hz, window, agreement, ...
    [label.classify.options]         # the classifier's own keywords (model = "...")
    [experts.motion]                 # one table per expert: its config's fields
    k_sigma = 4.0
    [experts.motion.segment]         # tighten its boxes to masks: method = "sam", model, ...
    [chat]                           # skytrace.models.chat.ChatConfig (model, base_url, ...)
    [acquire]                        # scorer, max_rounds, per_query, target_seconds, ...
    [acquire.filter]                 # FilterConfig
    [acquire.limits]                 # DownloadLimits
    [run]                            # executor, workers, address, lease_s, serve_classifier, ...

Every key is checked against the dataclass it fills: an unknown key (with the nearest
known one), a value of the wrong type or outside its allowed set, or an unknown expert is
a one-line :class:`~skytrace.types.SkytraceError` naming the key's full path.
"""

from __future__ import annotations

import dataclasses
import difflib
import os
import sys
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from skytrace.types import SkytraceError

SECTIONS = ("label", "experts", "chat", "acquire", "run")


@dataclass(frozen=True)
class FileConfig:
    """What a config file says, as the configs of each command (None: section absent)."""

    path: str | None = None
    label: Any = None  # LabelConfig
    chat: Any = None  # ChatConfig
    acquire: Any = None  # AcquireConfig (its label_config and chat left unset)
    run: dict[str, Any] = field(default_factory=dict)  # RunConfig fields but label
    intrinsics: Any = None  # as label_config takes it: [fx, fy, cx, cy] or a file


def _toml(path: Path) -> dict[str, Any]:
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover - Python 3.10
        import tomli as tomllib
    try:
        with path.open("rb") as fh:
            data: dict[str, Any] = tomllib.load(fh)
    except FileNotFoundError:
        raise SkytraceError(f"--config {path}: no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise SkytraceError(f"--config {path}: not valid TOML ({exc})") from None
    return data


def load(path: str | os.PathLike[str]) -> FileConfig:
    """Read and check a config file; the configs it describes, defaults elsewhere."""
    from skytrace.models.chat import ChatConfig
    from skytrace.run.acquire import AcquireConfig
    from skytrace.run.corpus import RunConfig
    from skytrace.run.label import LabelConfig

    file = Path(path)
    data = _toml(file)
    _unknown(data, SECTIONS, "")
    for section in SECTIONS:
        if section in data:
            _table(data[section], section)
    label_data = dict(data.get("label", {}))
    intrinsics = label_data.pop("intrinsics", None)
    classify = dict(_table(label_data.get("classify", {}), "label.classify"))
    # The options as a [label.classify.options] table, or as the field's own name written
    # as an inline table: the same options.
    key = "options" if "options" in classify else "classifier_options"
    if key == "options" or isinstance(classify.get(key), dict):
        classify["classifier_options"] = _pairs(classify.pop(key), f"label.classify.{key}")
        label_data["classify"] = classify
    experts = _table(data.get("experts", {}), "experts")
    if experts:
        label_data["expert_options"] = tuple(
            (name, _pairs(opts, f"experts.{name}")) for name, opts in sorted(experts.items())
        )
    label = build(LabelConfig, label_data, "label") if "label" in data or experts else None
    if label is not None:
        check_expert_options(label)
    chat = build(ChatConfig, data["chat"], "chat") if "chat" in data else None
    acquire = None
    if "acquire" in data:
        raw = dict(_table(data["acquire"], "acquire"))
        limits = raw.pop("limits", None)
        for forbidden in ("label", "label_config", "chat", "policy"):
            if forbidden in raw:
                raise SkytraceError(
                    f"{file}: acquire.{forbidden} is not set here ([label] and [chat] are "
                    "their own sections; download limits go in [acquire.limits])"
                )
        if "scorer_options" in raw:
            raw["scorer_options"] = _pairs(raw["scorer_options"], "acquire.scorer_options")
        if limits is not None:
            # Built with the rest, so its errors are named acquire.policy.limits.
            raw["policy"] = {"limits": limits}
        acquire = build(AcquireConfig, raw, "acquire")
    run: dict[str, Any] = {}
    if "run" in data:
        raw = _table(data["run"], "run")
        if "label" in raw:
            raise SkytraceError(f"{file}: run.label: the labelling settings go in [label]")
        built = build(RunConfig, raw, "run")
        run = {key: getattr(built, key) for key in raw}  # what the file set, checked and converted
    return FileConfig(str(file), label, chat, acquire, run, intrinsics)


def check_expert_options(label: Any) -> None:
    """Every expert named exists, and each ``[experts.NAME]`` table names an expert of the
    run and fits its config."""
    from skytrace import registry

    for name in label.experts:
        registry.resolve("experts", name)
    for name, options in label.expert_options:
        if name not in label.experts:
            raise SkytraceError(
                f"experts.{name}: not among label.experts ({', '.join(label.experts)})"
            )
        expert_from_options(name, dict(options), dry_run=True)


def expert_from_options(name: str, options: dict[str, Any], *, dry_run: bool = False) -> Any:
    """The expert ``name`` with ``options`` filled into its ``config`` dataclass (or passed
    as keywords to a plugin that has none). ``dry_run`` checks without building."""
    from skytrace import registry
    from skytrace.experts.segment import segmented

    options = dict(options)
    segment = options.pop("segment", None)  # [experts.NAME.segment]: skytrace.experts.segment
    factory = registry.resolve("experts", name)
    config_type = config_type_of(factory)
    if config_type is not None:
        cfg = build(config_type, options, f"experts.{name}")
        expert = None if dry_run else factory(config=cfg)
    else:
        expert = None if dry_run else factory(**options)
    if segment is None:
        return expert
    return segmented(expert, segment, f"experts.{name}.segment", dry_run=dry_run)


def config_type_of(factory: Any) -> type | None:
    """The dataclass of a part's ``config`` field, or None for a part configured otherwise."""
    if not (isinstance(factory, type) and dataclasses.is_dataclass(factory)):
        return None
    config_type = _hints(factory).get("config")
    if isinstance(config_type, type) and dataclasses.is_dataclass(config_type):
        return config_type
    return None


def _hints(cls: type) -> dict[str, Any]:
    """Field types, with names some modules import only for type checkers resolved too."""
    from skytrace.run.label import LabelConfig

    return typing.get_type_hints(cls, localns={"LabelConfig": LabelConfig})


def _fields(cls: type) -> tuple[dataclasses.Field[Any], ...]:
    return dataclasses.fields(cls)


def _pairs(value: object, where: str) -> tuple[tuple[str, Any], ...]:
    """A table of keyword options as the configs hold them: sorted (key, value) pairs."""
    return tuple(sorted(_table(value, where).items()))


def _table(value: object, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise SkytraceError(f"{where}: expected a table, got {type(value).__name__} {value!r}")
    return value


def _unknown(data: dict[str, Any], known: typing.Iterable[str], where: str) -> None:
    known = list(known)
    for key in data:
        if key not in known:
            near = difflib.get_close_matches(key, known, n=1)
            hint = f" (did you mean {near[0]}?)" if near else f"; known: {', '.join(known)}"
            raise SkytraceError(f"unknown key {where}{key}{hint}")


def build(cls: type, data: object, where: str) -> Any:
    """An instance of dataclass ``cls`` from a TOML table: every key checked and converted."""
    table = _table(data, where)
    hints = _hints(cls)
    fields = {f.name: f for f in _fields(cls) if f.init}
    _unknown(table, fields, f"{where}.")
    values = {key: _convert(hints[key], value, f"{where}.{key}") for key, value in table.items()}
    try:
        return cls(**values)
    except SkytraceError as exc:
        raise SkytraceError(f"{where}: {exc}") from None
    except (TypeError, ValueError) as exc:
        raise SkytraceError(f"{where}: {exc}") from None


def _convert(kind: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(kind)
    args = typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for option in (a for a in args if a is not type(None)):
            try:
                return _convert(option, value, where)
            except SkytraceError as exc:
                errors.append(str(exc))
        raise SkytraceError(errors[0] if errors else f"{where}: unexpected {value!r}")
    if origin is typing.Literal:
        if value not in args:
            raise SkytraceError(f"{where}: must be {' | '.join(map(str, args))}, got {value!r}")
        return value
    if dataclasses.is_dataclass(kind) and isinstance(kind, type):
        return build(kind, value, where)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise SkytraceError(f"{where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        return tuple(value)
    if kind is Any:
        return value
    if kind is bool:
        if not isinstance(value, bool):
            raise SkytraceError(f"{where}: expected true or false, got {value!r}")
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise SkytraceError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise SkytraceError(f"{where}: expected an integer, got {value!r}")
        return value
    if kind is str:
        if not isinstance(value, str):
            raise SkytraceError(f"{where}: expected a string, got {value!r}")
        return value
    raise SkytraceError(f"{where}: cannot be set from a config file")


def as_toml(values: dict[str, Any]) -> str:
    """A resolved config as TOML text (``skytrace config show``); None values are left out."""
    lines: list[str] = []

    def emit(table: dict[str, Any], prefix: str) -> None:
        scalars = {k: v for k, v in table.items() if not isinstance(v, dict) and v is not None}
        if prefix and (scalars or not table):
            lines.append(f"\n[{prefix}]")
        for k, v in scalars.items():
            lines.append(f"{k} = {_toml_value(v)}")
        for k, v in table.items():
            if isinstance(v, dict):
                emit(v, f"{prefix}.{k}" if prefix else k)

    emit(values, "")
    return "\n".join(lines).lstrip("\n") + "\n"


def _toml_value(v: Any) -> str:
    import json

    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return json.dumps(str(v))
