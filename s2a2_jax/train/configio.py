"""Policy configs as JSON: the dict stored in every checkpoint's meta, and back.

``config_to_dict(cfg)`` is ``{"policy": <registered name>, <field>: <JSON value>, ...}``;
:func:`config_from_dict` rebuilds an equal config (tuples, nested dataclasses and
``NormStats`` included). Fields missing from the dict take the class defaults.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np


def to_jsonable(x: Any) -> Any:
    """``x`` as JSON-ready values: objects with ``to_dict()`` and dataclasses as dicts,
    tuples as lists, arrays as nested lists, numpy scalars as Python scalars.

    Raises:
        ValueError: a value of another type (names it).
    """
    if hasattr(x, "to_dict") and callable(x.to_dict):
        return to_jsonable(x.to_dict())
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: to_jsonable(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, Mapping):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, jax.Array)):
        return np.asarray(x).tolist()
    if isinstance(x, np.generic):
        return x.item()
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    raise ValueError(f"cannot store {type(x).__name__} value {x!r} in the config JSON")


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """A JSON-ready dict of a policy config: ``{"policy": cfg.name, <field>: value, ...}``.

    Raises:
        ValueError: ``cfg`` is not a dataclass, or holds a value JSON cannot store.
    """
    if not dataclasses.is_dataclass(cfg):
        raise ValueError(f"expected a policy config dataclass, got {type(cfg).__name__}")
    out = {"policy": getattr(type(cfg), "name", type(cfg).__name__)}
    for f in dataclasses.fields(cfg):
        out[f.name] = to_jsonable(getattr(cfg, f.name))
    return out


def _from_jsonable(value: Any, template: Any, name: str) -> Any:
    """``value`` (JSON) converted to the type of ``template`` (the default of field ``name``)."""
    if value is None:
        return None
    if name == "norm_stats":
        from policies.base import NormStats

        return NormStats.from_dict(value)
    if dataclasses.is_dataclass(template) and isinstance(value, Mapping):
        kw = {}
        for f in dataclasses.fields(template):
            if f.name in value:
                kw[f.name] = _from_jsonable(value[f.name], getattr(template, f.name), f.name)
        return type(template)(**kw)
    if isinstance(template, tuple) and isinstance(value, list):
        if template and all(isinstance(t, tuple) for t in template):
            return tuple(_from_jsonable(v, template[0], name) for v in value)
        return tuple(_from_jsonable(v, None, name) if isinstance(v, list) else v for v in value)
    if isinstance(value, list):
        return tuple(_from_jsonable(v, None, name) if isinstance(v, list) else v for v in value)
    return value


def config_from_dict(d: Mapping[str, Any], cls: type | None = None) -> Any:
    """Rebuilds a policy config from :func:`config_to_dict` output.

    Args:
        d: the dict (``d["policy"]`` names the registered policy).
        cls: the config class (default ``policies.config_class(d["policy"])``).

    Raises:
        ValueError: no ``policy`` entry and no ``cls``, or a stored field the class lacks.
    """
    d = dict(d)
    name = d.pop("policy", None)
    if cls is None:
        import policies

        if name is None:
            raise ValueError("config dict has no 'policy' entry; pass cls explicitly")
        cls = policies.config_class(name)
    template = cls(**{k: d[k] for k in ("condition",) if k in d})
    kw = {}
    fields = {f.name for f in dataclasses.fields(cls)}
    for k, v in d.items():
        if k not in fields:
            raise ValueError(f"field {k!r} of the stored config is not a field of {cls.__name__}")
        kw[k] = _from_jsonable(v, getattr(template, k), k)
    if "map_norm" in fields and "map_norm" not in d:
        kw["map_norm"] = "identity"  # saved before the field existed: trained on the raw map
    return cls(**kw)
