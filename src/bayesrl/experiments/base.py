"""What an experiment is: a typed config, its algorithms, and a function per (config, algorithm,
run) cell. Everything else — seeding, storage, resume, backends, reports — is the runner's.

An experiment module in :mod:`bayesrl.experiments` defines ``EXPERIMENT`` (an
:class:`Experiment`) and optionally ``FIGURES`` (thesis figures it reproduces); the
registry finds it by itself, so adding an experiment is adding that one module.

Config dataclasses document each field with a docstring placed under it (as CleanRL does);
:func:`config_keys` reads them back from the source, so ``bayesrl show`` prints them.
Fields may be nested dataclasses (an algorithm's settings); their keys are dotted,
``olpomdp.step_size``.
"""

from __future__ import annotations

import ast
import dataclasses
import gzip
import inspect
import io
import math
import os
import pickle
import textwrap
import time
import types
import typing
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any, Literal, TypeVar

import numpy as np

from bayesrl.errors import ConfigError, ResultsWarning
from bayesrl.utils import NONFINITE, atomic_write, check_positive_int


@dataclass(frozen=True)
class CellResult:
    """What one (algorithm, run) cell produces.

    Attributes:
        rows: the learning curve, ``(x, value)`` pairs in increasing x.
        metrics: per-run values for the summary (numbers such as episodes to the threshold,
            NaN or None where undefined; short strings such as a role partition).
        posteriors: named ArviZ ``InferenceData`` to store as NetCDF and diagnose.
    """

    rows: list[tuple[float, float]]
    metrics: dict[str, Any] = field(default_factory=dict)
    posteriors: dict[str, Any] = field(default_factory=dict)


class _SafeUnpickler(pickle.Unpickler):
    """Unpickles numpy arrays and scalars, builtins' containers and numbers, and this
    package's own classes; refuses every other global (such as ``os.system``), so a partial
    file from elsewhere — a clone of someone's results — cannot run code when it is loaded
    (the restricted unpickler of the :mod:`pickle` documentation)."""

    NUMPY = frozenset(
        {
            ("numpy", "ndarray"),
            ("numpy", "dtype"),
            ("numpy.core.multiarray", "_reconstruct"),
            ("numpy.core.multiarray", "scalar"),
            ("numpy._core.multiarray", "_reconstruct"),
            ("numpy._core.multiarray", "scalar"),
            ("numpy.core.numeric", "_frombuffer"),
            ("numpy._core.numeric", "_frombuffer"),
        }
    )

    def find_class(self, module: str, name: str) -> Any:
        ours = module == "bayesrl" or module.startswith("bayesrl.")
        if ours and isinstance(cls := super().find_class(module, name), type):
            return cls
        if (module, name) in self.NUMPY or module.startswith("numpy.dtypes"):
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"{module}.{name} is not allowed in a partial cell")


_GZIP_MAGIC = b"\x1f\x8b"
_T = TypeVar("_T")


class CellState:
    """A long cell's saved progress, so that a killed run goes on from its last curve point.

    A resumable experiment's cell function (``Experiment(resumable=True)``) is called with
    ``state=``: it calls :meth:`load` once at its start (None: begin afresh) and :meth:`save`
    at each curve point with everything it needs to go on — its randomness included, so a
    resumed cell reaches the numbers an uninterrupted one does. The runner gives each cell
    ``OUT/partial/<cell>.pkl`` and deletes the file once the finished cell is stored, so a
    cell of several hours can be built over several sessions and machines: the file is
    committed with the figure's results while the cell runs. It is a gzip-compressed pickle
    (a BPS cell's stored battles shrink 15-fold; uncompressed saves still load) of numpy arrays,
    builtins and this package's classes, keyed by the cell (results fingerprint, algorithm,
    run, seed) and read by a restricted unpickler that refuses any other global, so loading
    one runs no foreign code. A file with another key, or one that cannot be read or
    restored (:meth:`reject`), is set aside as ``<cell>.pkl.rejected`` with a
    :class:`~bayesrl.errors.ResultsWarning` and the cell starts afresh.

    Args:
        path: the file (None: nothing is saved, :meth:`load` finds nothing).
        key: what identifies the cell; a saved file with another key is not this cell's.
        code: the code version of this session (the first session's is kept in the file).

    Attributes:
        seconds_before: wall time of the earlier sessions up to their last save (work after
            a session's last save is lost and not counted).
        resumes: how many times the cell has been resumed from a save.
        first_code: the code version the cell began under.
    """

    FORMAT = 1

    def __init__(self, path: Path | str | None, key: Mapping[str, Any], code: str = "") -> None:
        self.path = None if path is None else Path(path)
        self.key = dict(key)
        self.seconds_before = 0.0
        self.resumes = 0
        self.first_code = code
        self._code = code
        self._started = time.perf_counter()

    def load(self) -> Any | None:
        """The payload of the last :meth:`save` of this cell, or None if there is none."""
        if self.path is None or not self.path.exists():
            return None
        try:
            data = self.path.read_bytes()
            if data[:2] == _GZIP_MAGIC:  # saves are compressed; older ones are not
                data = gzip.decompress(data)
            record = _SafeUnpickler(io.BytesIO(data)).load()
            ok = isinstance(record, dict) and record.get("format") == self.FORMAT
            why = "" if ok else f"it is not a format-{self.FORMAT} partial cell"
            if ok and record.get("key") != self.key:
                why = f"it belongs to {record.get('key')}, not {self.key}"
        except Exception as err:  # truncated, foreign or refused: set aside, start afresh
            record, why = None, f"it cannot be read ({type(err).__name__}: {err})"
        if why:
            self.reject(why)
            return None
        self.seconds_before = float(record["seconds"])
        self.resumes = int(record["resumes"]) + 1
        self.first_code = str(record.get("code", ""))
        self._started = time.perf_counter()
        return record["payload"]

    def resume(self, restore: Callable[[Any], _T], *rngs: np.random.Generator) -> _T | None:
        """``restore(payload)`` of this cell's save, or None when there is none or it cannot
        be restored (a save of another version of this code): then the file is set aside
        (:meth:`reject`) and ``rngs``, which ``restore`` may have moved, are set back to
        their states at this call, so the cell starts as if no file had been there."""
        saved = self.load()
        if saved is None:
            return None
        states = [rng.bit_generator.state for rng in rngs]
        try:
            return restore(saved)
        except Exception as err:
            self.reject(f"it cannot be restored ({type(err).__name__}: {err})")
            for rng, before in zip(rngs, states, strict=True):
                rng.bit_generator.state = before
            return None

    def reject(self, why: str) -> None:
        """Set the saved file aside (``.rejected``, never deleted) and start afresh."""
        assert self.path is not None
        target = self.path.with_name(self.path.name + ".rejected")
        if self.path.exists():
            os.replace(self.path, target)
        warnings.warn(
            f"partial cell {self.path} not used, the cell starts afresh: {why}; "
            f"moved to {target.name}",
            ResultsWarning,
            stacklevel=2,
        )
        self.seconds_before, self.resumes, self.first_code = 0.0, 0, self._code
        self._started = time.perf_counter()

    @property
    def seconds(self) -> float:
        """Wall time of the cell so far, the earlier sessions' included."""
        return self.seconds_before + time.perf_counter() - self._started

    def save(self, payload: Any) -> None:
        """Store ``payload`` atomically (readers see the previous save or this one)."""
        if self.path is None:
            return
        record = {
            "format": self.FORMAT,
            "key": self.key,
            "seconds": self.seconds,
            "resumes": self.resumes,
            "code": self.first_code,
            "payload": payload,
        }
        data = pickle.dumps(record, protocol=pickle.HIGHEST_PROTOCOL)
        atomic_write(self.path, gzip.compress(data, compresslevel=6, mtime=0))


def idata_payload(idata: Any) -> dict[str, dict[str, Any]]:
    """An ArviZ ``InferenceData`` as builtins and numpy arrays, for a :meth:`CellState.save`
    (whose restricted unpickler refuses xarray's classes): each group's
    ``Dataset.to_dict(data="array")``. :func:`idata_from_payload` inverts it exactly
    (values, dtypes, coords, dims and attributes)."""
    return {group: idata[group].to_dict(data="array") for group in idata.groups()}


def idata_from_payload(payload: Mapping[str, Mapping[str, Any]]) -> Any:
    """The ``InferenceData`` of an :func:`idata_payload`."""
    import arviz as az
    import xarray as xr

    groups: dict[str, Any] = {g: xr.Dataset.from_dict(dict(d)) for g, d in payload.items()}
    return az.InferenceData(**groups)


CellFn = Callable[..., CellResult]
HeadlineFn = Callable[[Any, Mapping[str, Sequence[CellResult]]], dict[str, Any]]
#: ``inapplicable(config) -> {algorithm: why it does not apply to config}``.
InapplicableFn = Callable[[Any], dict[str, str]]
#: ``memory_estimate(config, algorithm) -> ({array: bytes}, the settings that lower them)``.
MemoryFn = Callable[[Any, str], tuple[dict[str, float], str]]


@dataclass(frozen=True)
class Experiment:
    """An experiment family of the thesis.

    Attributes:
        name: the CLI name (``bayesrl run NAME``).
        title: one line for ``bayesrl list``.
        config_cls: the frozen config dataclass; ``config_cls()`` is the default config.
        algorithms: algorithm name → one-line description with its citation.
        run_cell: ``run_cell(config, algorithm, rng, progress=False) -> CellResult``; with
            ``resumable``, also ``state=`` (a :class:`CellState`, None outside the runner).
        x_label, value_label: axis labels of the learning curves.
        value_definition: what ``value`` means precisely (printed in the summary).
        headline: optional ``headline(config, cells_by_algorithm) -> dict`` of summary
            metrics across runs.
        inapplicable: optional ``inapplicable(config) -> {algorithm: reason}``, the
            algorithms that cannot run under ``config`` (refused up front, left out of the
            default set).
        memory_estimate: optional ``memory_estimate(config, algorithm) -> (parts, advice)``,
            the estimated bytes of one cell's big allocations by name and the settings
            that lower them, checked against the memory budget before a run starts.
        added_keys: config keys (dotted) added after results directories were written,
            each with the value that reproduces the code before the key existed: a stored
            config without the key continues under a config that sets it to that value
            (any other value is another config). Only keys whose value truly reproduces the
            old code belong here.
        resumable: the cells save their progress at curve points and resume from it
            (:class:`CellState`); for cells that run for hours.
    """

    name: str
    title: str
    config_cls: type
    algorithms: Mapping[str, str]
    run_cell: CellFn
    x_label: str
    value_label: str
    value_definition: str
    headline: HeadlineFn | None = None
    inapplicable: InapplicableFn | None = None
    memory_estimate: MemoryFn | None = None
    added_keys: Mapping[str, Any] = field(default_factory=dict)
    resumable: bool = False

    def default_config(self) -> Any:
        return self.config_cls()

    def default_algorithms(self, config: Any) -> list[str]:
        """The algorithms that apply to ``config``, in their listed order."""
        skip = self.inapplicable(config) if self.inapplicable is not None else {}
        return [a for a in self.algorithms if a not in skip]

    def check_algorithms(self, names: Sequence[str], config: Any = None) -> list[str]:
        """``names`` if all are known (and, given ``config``, apply to it), else
        :class:`ConfigError` naming the bad one and the allowed ones."""
        if not names:
            raise ConfigError(
                f"no algorithm given; expected one or more of {', '.join(self.algorithms)}"
            )
        for name in names:
            if name not in self.algorithms:
                raise ConfigError(
                    f"unknown algorithm {name!r} for experiment {self.name!r}; "
                    f"expected one of {', '.join(self.algorithms)}"
                )
        if len(set(names)) != len(names):
            raise ConfigError(f"algorithms listed twice in {','.join(names)}")
        if config is not None and self.inapplicable is not None:
            skip = self.inapplicable(config)
            for name in names:
                if name in skip:
                    raise ConfigError(
                        f"algorithm {name!r} does not apply here: {skip[name]}; "
                        f"applicable: {', '.join(self.default_algorithms(config))}"
                    )
        return list(names)


@dataclass(frozen=True)
class Figure:
    """A thesis figure that ``bayesrl reproduce`` knows.

    Attributes:
        id: ``fig5.6`` etc.
        title: what the figure shows in the thesis.
        experiment: the experiment name.
        algorithms: the curves of the figure.
        settings: config overrides giving the thesis's settings.
        runs: runs the thesis averaged over.
        quick_settings: overrides of ``settings`` for ``--quick`` (minutes on 2 cores).
        quick_runs: runs for ``--quick``.
    """

    id: str
    title: str
    experiment: str
    algorithms: tuple[str, ...]
    settings: Mapping[str, Any]
    runs: int
    quick_settings: Mapping[str, Any]
    quick_runs: int


@dataclass(frozen=True)
class ConfigKey:
    """One settable key of a config: dotted name, type, default and meaning."""

    name: str
    type: Any
    default: Any
    doc: str

    @property
    def type_name(self) -> str:
        if typing.get_origin(self.type) is Literal:
            return "{" + ",".join(str(a) for a in typing.get_args(self.type)) + "}"
        return getattr(self.type, "__name__", str(self.type))


@cache
def field_docs(cls: type) -> dict[str, str]:
    """The first paragraph of the docstring written under each field of dataclass ``cls``.

    A field's docstring is the string literal right after its annotated assignment (as
    CleanRL writes them). Its first paragraph is the text up to the first blank line,
    whitespace-collapsed to one line: what ``bayesrl show`` prints for the key. Further
    paragraphs are for readers of the source only. Fields without a docstring are left out.
    """
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError):  # pragma: no cover - source unavailable
        return {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    docs: dict[str, str] = {}
    for node, nxt in zip(body, [*body[1:], None], strict=True):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            lines = nxt.value.value.strip().splitlines()
            end = next((i for i, line in enumerate(lines) if not line.strip()), len(lines))
            docs[node.target.id] = " ".join(" ".join(lines[:end]).split())
    return docs


def config_keys(cls: type, prefix: str = "") -> list[ConfigKey]:
    """Every settable key of config dataclass ``cls``, nested dataclasses flattened."""
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    keys: list[ConfigKey] = []
    for f in dataclasses.fields(cls):
        kind = hints[f.name]
        factory: Callable[[], Any] = f.default_factory  # type: ignore[assignment]
        default = f.default if f.default is not dataclasses.MISSING else factory()
        if dataclasses.is_dataclass(kind):
            keys.extend(config_keys(typing.cast(type, kind), prefix=f"{prefix}{f.name}."))
        else:
            keys.append(ConfigKey(f"{prefix}{f.name}", kind, default, docs.get(f.name, "")))
    return keys


def _parse(key: ConfigKey, text: str) -> Any:
    kind = key.type
    args = typing.get_args(kind)
    if type(None) in args and len(args) == 2:  # ``X | None``: "none" or an X
        if text.lower() == "none":
            return None
        (inner,) = (a for a in args if a is not type(None))
        return _parse(dataclasses.replace(key, type=inner), text)
    if typing.get_origin(kind) is Literal:
        allowed = typing.get_args(kind)
        if text not in allowed:
            raise ConfigError(
                f"{key.name}={text!r} is not allowed; "
                f"expected one of {', '.join(map(str, allowed))}"
            )
        return text
    if kind is bool:
        lowered = text.lower()
        if lowered not in ("true", "false", "1", "0"):
            raise ConfigError(f"{key.name}={text!r} is not a boolean; expected true or false")
        return lowered in ("true", "1")
    if kind is int:
        try:
            return int(text)
        except ValueError:
            raise ConfigError(f"{key.name}={text!r} is not an integer") from None
    if kind is float:
        try:
            return float(text)
        except ValueError:
            raise ConfigError(f"{key.name}={text!r} is not a number") from None
    if kind is str:
        return text
    if tuple in _type_origins(kind):
        return _parse_literal(key, text)
    raise ConfigError(
        f"{key.name} has type {key.type_name}, which cannot be set from the command line"
    )


def _parse_literal(key: ConfigKey, text: str) -> Any:
    """A tuple-valued key from Python literal syntax: ``64,64`` or ``(64, 64)`` for
    ``tuple[int, ...]``, ``3`` or ``3,3,5`` for ``int | tuple[int, ...]``,
    ``(-1, 1), (0, 2)`` for pairs."""
    try:
        value = ast.literal_eval(text.strip())
    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
        raise ConfigError(
            f"{key.name}={text!r} is not understood; expected {key.type_name}, written like 1,2,3"
        ) from None
    coerced = _coerce(value, key.type)
    if coerced is _NO:
        # one element of a tuple type written without its comma: "64" for (64,)
        coerced = _coerce((value,), key.type)
    if coerced is _NO:
        raise ConfigError(f"{key.name}={text!r} is not a {key.type_name}; write it like 1,2,3")
    return coerced


_NO = object()


def _coerce(value: Any, kind: Any) -> Any:
    """``value`` as type ``kind`` (ints accepted for floats, lists for tuples), or ``_NO``."""
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):
        for member in args:
            if (out := _coerce(value, member)) is not _NO:
                return out
        return _NO
    if kind is type(None):
        return None if value is None else _NO
    if kind is bool:
        return value if isinstance(value, bool) else _NO
    if kind is int:
        return value if isinstance(value, int) and not isinstance(value, bool) else _NO
    if kind is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        return float(value) if ok else _NO
    if kind is str:
        return value if isinstance(value, str) else _NO
    if origin is tuple and isinstance(value, tuple | list):
        if len(args) == 2 and args[1] is Ellipsis:
            items = [_coerce(v, args[0]) for v in value]
        elif len(args) == len(value):
            items = [_coerce(v, a) for v, a in zip(value, args, strict=True)]
        else:
            return _NO
        return _NO if any(i is _NO for i in items) else tuple(items)
    return _NO


def _replace(config: Any, path: list[str], value: Any) -> Any:
    head, *rest = path
    if not rest:
        return dataclasses.replace(config, **{head: value})
    return dataclasses.replace(config, **{head: _replace(getattr(config, head), rest, value)})


def apply_settings(config: Any, settings: Mapping[str, Any]) -> Any:
    """``config`` with dotted ``settings`` applied; strings are parsed by the key's type.

    Raises:
        ConfigError: an unknown key, a value of the wrong type, or a value the config's
            ``validate`` rejects.
    """
    keys = {k.name: k for k in config_keys(type(config))}
    for name, raw in settings.items():
        if name not in keys:
            raise ConfigError(f"unknown key {name!r}; `bayesrl show` lists the keys")
        value = _parse(keys[name], raw) if isinstance(raw, str) else raw
        try:
            config = _replace(config, name.split("."), value)
        except (TypeError, ValueError) as err:  # a settings dataclass's own checks
            raise ConfigError(f"{name}={raw!r} rejected: {err}") from None
    validate(config)
    return config


def validate(config: Any) -> None:
    """Call ``validate()`` on the config and each nested settings dataclass; wrap errors."""
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            try:
                validate(value)
            except ConfigError as err:
                raise ConfigError(f"{f.name}.{err}") from None
    check = getattr(config, "validate", None)
    if check is not None:
        try:
            check()
        except ConfigError:
            raise
        except ValueError as err:
            raise ConfigError(str(err)) from None


def config_to_dict(config: Any) -> dict[str, Any]:
    """The config as a nested JSON-ready dict."""
    return dataclasses.asdict(config)


def _type_origins(kind: Any) -> set[Any]:
    """The origins of a type hint and of the members of a union: ``tuple[int, ...] | None``
    gives {tuple, NoneType}."""
    args = typing.get_args(kind)
    origin = typing.get_origin(kind)
    if origin in (typing.Union, types.UnionType):
        return set().union(*(_type_origins(a) for a in args))
    return {origin or kind}


def config_from_dict(cls: type, data: Mapping[str, Any]) -> Any:
    """Rebuild a (nested) config dataclass from :func:`config_to_dict`'s output."""
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in data:
            kind = hints[f.name]
            value = data[f.name]
            if dataclasses.is_dataclass(kind):
                value = config_from_dict(typing.cast(type, kind), value)
            elif isinstance(value, list) and tuple in _type_origins(kind):
                value = tuple(value)  # JSON (manifest, summary) turns tuples into lists
            elif value is None and float in _type_origins(kind):
                if type(None) not in _type_origins(kind):
                    value = math.nan  # older files: a non-finite float stored as null
            elif isinstance(value, str) and value in NONFINITE:
                if float in _type_origins(kind) and str not in _type_origins(kind):
                    value = NONFINITE[value]  # non-finite floats are stored as strings
            kwargs[f.name] = value
    return cls(**kwargs)


def headline_entry(results: Sequence[CellResult], keys: Sequence[str]) -> dict[str, Any]:
    """One algorithm's headline: per metric key, its mean over the runs where it is defined
    (None where it is nowhere), and the mean first and last curve values (``curve_first``,
    ``curve_last``)."""
    entry: dict[str, Any] = {}
    for key in keys:
        values = [float(v) for r in results if (v := r.metrics.get(key)) is not None]
        entry[key] = float(np.mean(values)) if values else None
    if results and results[0].rows:
        entry["curve_first"] = float(np.mean([r.rows[0][1] for r in results]))
        entry["curve_last"] = float(np.mean([r.rows[-1][1] for r in results]))
    return entry


def positive_int(name: str, value: int) -> None:
    """Raise :class:`ConfigError` unless ``value`` is a positive integer."""
    check_positive_int(name, value, ConfigError)


def in_range(name: str, value: float, low: float, high: float) -> None:
    """Raise :class:`ConfigError` unless ``low <= value <= high`` (finite)."""
    if not (isinstance(value, int | float) and math.isfinite(value) and low <= value <= high):
        raise ConfigError(f"{name} must lie in [{low}, {high}], got {value!r}")
