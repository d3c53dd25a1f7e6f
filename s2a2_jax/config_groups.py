"""The nested groups of the run config: ``--model.*`` and ``--audio.*``, and their resolution.

Both are generated from the dataclasses they reach (:func:`overrides_class`): one
``T | None = None`` field per supported field of the source classes, None meaning "not given";
the help of each flag is the source field's docstring. :class:`ModelOverrides` covers the four
policy config classes (``policies.config_class``); :class:`AudioSettings` covers the microphone
arrays, the room and ``audio.frontend.AudioConfig``. :func:`resolve_model` and
:func:`resolve_audio` fill every field not given from the policy preset and the front-end preset.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import textwrap
import types
import typing
from typing import Annotated, Any, Literal, Union, get_args, get_origin

import tyro

import policies
from audio import frontend, spatial_map, spotforming
from s2a2_jax import vocab
from s2a2_jax.pipeline import DEFAULT_ABSORPTION


def choice_arg(kind: str, valid: tuple[str, ...]) -> tyro.constructors.PrimitiveConstructorSpec:
    """Parses one of ``valid``; a bad value is :func:`s2a2_jax.vocab.unknown`'s error."""
    return tyro.constructors.PrimitiveConstructorSpec(
        nargs=1,
        metavar="{" + ",".join(valid) + "}",
        instance_from_str=lambda args: vocab.check_choice(kind, args[0], valid),
        is_instance=lambda x: x is None or x in valid,
        str_from_instance=lambda x: [str(x)],
    )


_SCALARS = (int, float, bool, str)


def field_docs(cls: type) -> dict[str, str]:
    """Field docstrings (the string literal after each annotated field) of ``cls`` and bases."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError, SyntaxError):
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for node, nxt in zip(body, body[1:], strict=False):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)
            ):
                docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def _supported(tp: Any) -> bool:
    """Whether ``tp`` is a scalar, a tuple of scalars, or one of those or None."""
    if tp in _SCALARS:
        return True
    origin, args = get_origin(tp), get_args(tp)
    if origin is tuple:
        return all(a is Ellipsis or a in _SCALARS for a in args)
    if origin in (Union, types.UnionType):
        rest = [a for a in args if a is not type(None)]
        return len(rest) == 1 and _supported(rest[0])
    return False


def _metavar(tp: Any) -> str:
    origin, args = get_origin(tp), get_args(tp)
    if origin in (Union, types.UnionType):
        return _metavar(next(a for a in args if a is not type(None))) + "|none"
    if origin is tuple:
        if Ellipsis in args:
            return f"{args[0].__name__.upper()} [...]"
        return " ".join(a.__name__.upper() for a in args)
    return tp.__name__.upper()


def overrides_class(
    name: str,
    doc: str,
    sources: dict[str, type],
    skip: frozenset[str],
    choices: dict[str, tuple[str, ...]],
    bases: tuple[type, ...] = (),
) -> type:
    """A frozen dataclass with one ``T | None = None`` field (None: "not given") for every
    supported field of the ``sources`` classes (label -> class). A field whose own type admits
    None takes the string ``"none"`` for None. Its help is the source field's docstring,
    prefixed with the labels of the classes that have it."""
    types_: dict[str, Any] = {}
    owners: dict[str, list[str]] = {}
    docs: dict[str, str] = {}
    for label, cls in sources.items():
        hints = typing.get_type_hints(cls)
        cls_docs = field_docs(cls)
        for f in dataclasses.fields(cls):
            tp = hints[f.name]
            if f.name in skip or not _supported(tp) or types_.get(f.name, tp) != tp:
                continue
            types_[f.name] = tp
            owners.setdefault(f.name, []).append(label)
            docs.setdefault(f.name, cls_docs.get(f.name, ""))
    fields = []
    for fname, tp in types_.items():
        prefix = "" if len(owners[fname]) == len(sources) else f"[{', '.join(owners[fname])}] "
        help_ = prefix + docs[fname]
        hint = "(default: the preset's)"
        if fname in choices:
            meta: tuple = (
                choice_arg(fname, choices[fname]),
                tyro.conf.arg(help=help_, help_behavior_hint=hint),
            )
            ann = Annotated[Literal[choices[fname]] | None, *meta]
        else:
            nullable = type(None) in get_args(tp)
            full = tp | Literal["none"] | None if nullable else tp | None
            arg = tyro.conf.arg(metavar=_metavar(tp), help=help_, help_behavior_hint=hint)
            ann = Annotated[full, arg]
        fields.append((fname, ann, dataclasses.field(default=None)))
    cls = dataclasses.make_dataclass(name, fields, bases=bases, frozen=True)
    cls.__doc__ = doc
    cls.__module__ = __name__
    return cls


def given(obj: Any) -> dict[str, Any]:
    """The fields of a dataclass that are not None."""
    return {
        f.name: getattr(obj, f.name)
        for f in dataclasses.fields(obj)
        if getattr(obj, f.name) is not None
    }


def from_none(value: Any) -> Any:
    return None if value == "none" else value


def to_none(value: Any) -> Any:
    return "none" if value is None else value


def tupled(value: Any) -> Any:
    """JSON lists back to tuples (dataclass fields here hold tuples)."""
    return tuple(tupled(v) for v in value) if isinstance(value, list) else value


#: Policy config fields ``--model.*`` does not reach: set by the run itself (condition, preset,
#: resolution, map channels, the robot's sizes, statistics) or structured (optimizer, phases).
_MODEL_SKIP = frozenset(
    "condition preset optimizer vqvae_optimizer image_hw map_hw spec_hw norm_stats "
    "n_map_channels d_state d_action n_cams phases".split()
)

ModelOverrides = overrides_class(
    "ModelOverrides",
    "Fields of the policy's config (None: the policy preset's value; see policies.config).",
    {name: policies.config_class(name) for name in vocab.POLICIES},
    _MODEL_SKIP,
    {},
)


@dataclasses.dataclass(frozen=True)
class TableSettings:
    """The grid of ``--stage table``: every task x policy x condition cell is trained with the
    run's budget (``n_seeds`` vmapped seeds) and evaluated, finished cells are skipped, and the
    results table is written beside the paper's figures."""

    tasks: tuple[vocab.Task, ...] = ("localization",)
    """Tasks of the grid (columns of the table)."""
    policies: tuple[vocab.Policy, ...] = ("act",)
    """Policies of the grid (rows within each condition)."""
    conditions: tuple[vocab.Condition, ...] = ("baseline", "s2a2")
    """Input conditions of the grid (row groups)."""
    results_dir: str = ""
    """Folder of cells/*.json, table.md, table.csv, table.png (default: results/table_<preset>)."""


@dataclasses.dataclass(frozen=True)
class SweepSettings:
    """The grid of ``--stage sweep``: the sensitivity of the S2A2 model (ACT on the
    localization task by default) to one audio setting at a time, the others at their
    defaults (4 arrays, 10 Hz, map variant A). Each point is a run (collect or re-featurize,
    train, evaluate); finished points are skipped; the figure is written beside them."""

    axes: tuple[Literal["n_arrays", "audio_rate_hz", "map_variant"], ...] = (
        "n_arrays",
        "audio_rate_hz",
        "map_variant",
    )
    """Settings swept (one panel each)."""
    n_arrays: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7, 8)
    """Numbers of microphone arrays (--audio.n-arrays)."""
    audio_rate_hz: tuple[int, ...] = (1, 2, 3, 5, 6, 10, 15, 30)
    """Audio update rates in Hz (--audio-rate-hz; each divides the 30 Hz control rate)."""
    map_variant: tuple[str, ...] = ("A", "B", "C", "D", "E")
    """Spatial-map representations (--audio.map-variant)."""
    results_dir: str = ""
    """Folder of cells/*.json, sweep.csv, sweep.png (default: results/sweep_<preset>)."""


FrontendPreset = Literal["sim", "real"]
#: Values of the room and array fields of :class:`AudioSettings` not given.
ROOM_DEFAULTS = dict(frontend_preset="sim", n_arrays=4, absorption=DEFAULT_ABSORPTION, max_order=3)


@dataclasses.dataclass(frozen=True)
class _Room:
    frontend_preset: Annotated[
        FrontendPreset | None,
        choice_arg("front-end preset", get_args(FrontendPreset)),
        tyro.conf.arg(help_behavior_hint="(default: sim)"),
    ] = None
    """Front-end preset: sim (the paper's audio table) or real (the robot's differences)."""
    n_arrays: Annotated[
        int | None, tyro.conf.arg(metavar="INT", help_behavior_hint="(default: 4)")
    ] = None
    """Microphone arrays around the workspace (1 to 8; 8 microphones each)."""
    absorption: Annotated[
        float | None,
        tyro.conf.arg(metavar="FLOAT", help_behavior_hint=f"(default: {DEFAULT_ABSORPTION})"),
    ] = None
    """Energy absorption of the room's walls, in [0, 1)."""
    max_order: Annotated[
        int | None, tyro.conf.arg(metavar="INT", help_behavior_hint="(default: 3)")
    ] = None
    """Largest reflection order of the image-source room model."""


AudioSettings = overrides_class(
    "AudioSettings",
    "Arrays, room and front-end of the simulated audio (None: the default / the front-end "
    "preset's value).",
    {"front-end": frontend.AudioConfig},
    # The map and spectrogram sizes follow --image-size.
    frozenset("map_height map_width spec_height spec_width".split()),
    {
        "map_variant": spatial_map.MAP_VARIANTS,
        "doa_normalization": spatial_map.DOA_NORMALIZATIONS,
        "peak_mode": spotforming.PEAK_MODES,
        "spec_normalization": spotforming.SPEC_NORMALIZATIONS,
        "stft_window": ("hann",),
    },
    bases=(_Room,),
)


def resolve_audio(audio: Any) -> Any:
    """Every field of ``audio`` filled: the room defaults, then the front-end preset's values."""
    room = {
        k: d if getattr(audio, k) is None else getattr(audio, k) for k, d in ROOM_DEFAULTS.items()
    }
    fe = frontend.AudioConfig.preset(room["frontend_preset"])
    vals = {}
    for f in dataclasses.fields(audio):
        if f.name in ROOM_DEFAULTS:
            continue
        v = getattr(audio, f.name)
        vals[f.name] = v if v is not None else to_none(getattr(fe, f.name))
    out = AudioSettings(**room, **vals)
    frontend_config(out, 32)  # validates
    if not 1 <= out.n_arrays <= 8 or not 0 <= out.absorption < 1 or out.max_order < 0:
        raise ValueError(
            f"--audio.n-arrays must be in 1..8, --audio.absorption in [0, 1) and "
            f"--audio.max-order >= 0; got {out.n_arrays}, {out.absorption}, {out.max_order}"
        )
    return out


def frontend_config(audio: Any, image_size: int) -> Any:
    """The ``audio.frontend.AudioConfig`` of resolved audio settings at ``image_size`` px."""
    base = frontend.AudioConfig.preset(audio.frontend_preset or "sim")
    kw = {k: from_none(v) for k, v in given(audio).items() if k not in ROOM_DEFAULTS}
    kw.update(map_height=image_size, map_width=image_size)
    kw.update(spec_height=image_size, spec_width=image_size)
    return dataclasses.replace(base, **kw)


def map_channels(audio: Any) -> int:
    """Spatial-map channels of resolved audio settings (one per array; 3 for variant E)."""
    return 3 if audio.map_variant == "E" else int(audio.n_arrays)


def resolve_model(
    policy: str, policy_preset: str, condition: str, image_size: int, audio: Any, model: Any
) -> Any:
    """``model`` (:class:`ModelOverrides`) with every field of ``policy``'s config filled with
    the policy preset's value; fields of other policies stay None.

    Raises:
        ValueError: a field given that ``policy``'s config lacks (names the valid ones).
    """
    given_ = {k: from_none(v) for k, v in given(model).items()}
    valid = {f.name for f in dataclasses.fields(policies.config_class(policy))}
    reachable = sorted(valid & {f.name for f in dataclasses.fields(ModelOverrides)})
    for k in given_:
        if k not in valid:
            raise vocab.unknown(f"--model field of the {policy} config", k, reachable)
    pcfg = policy_config(policy, policy_preset, condition, image_size, audio, model)
    return ModelOverrides(**{k: to_none(getattr(pcfg, k)) for k in reachable})


def policy_config(
    policy: str,
    policy_preset: str,
    condition: str,
    image_size: int,
    audio: Any,
    model: Any,
    norm_stats: Any = None,
) -> Any:
    """The policy config: ``policy_preset`` with ``condition`` and the given ``model`` fields,
    at ``image_size`` px and the spatial map's channels of ``audio``, with ``norm_stats``."""

    s = image_size
    pcfg = policies.config(
        policy,
        preset=policy_preset,
        condition=condition,
        image_hw=(s, s),
        map_hw=(s, s),
        spec_hw=(s, s),
        n_map_channels=map_channels(audio),
        **{k: from_none(v) for k, v in given(model).items()},
    )
    if norm_stats is not None:
        pcfg = pcfg.with_norm_stats(norm_stats)
    return pcfg
