"""What a run's result depends on, as plain data: the content of a scenario, and where two differ.

`content(obj)` maps a scenario (or any of its parts) to nested dicts, lists, strings and
numbers: dataclasses field by field (with their type's name), tensors as lists of floats,
and callables (the plant's drift and diffusion, a FunctionSignal's functions) by their
qualified name, a SHA-256 of their source (`inspect.getsource`; where there is none, of the
code object: bytecode, constants and names) and the values they close over or default to.
Two scenarios with equal content simulate the same maths; an edited TOML, an edited plant
function or a `dataclasses.replace`d bound changes it. `differences(a, b)` lists the dotted
paths where two contents differ, for messages.

Free-text fields that do not enter the maths (`Scenario.notes`) are left out.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import inspect
import math
import types
from typing import Any

import torch

__all__ = ["callable_content", "content", "describe_differences", "differences"]

_SKIP_FIELDS = {"notes"}
# Fields added with a default that keeps the earlier meaning: left out while they hold it, so that
# fingerprints (checkpoints, ledgers) made before they existed still match.
_SKIP_WHEN_NONE = {"variant", "k_I", "Gamma", "ell"}
_LIST_UP_TO = 64  # tensors with more entries are kept as a digest of their float64 bytes


def _sha(text: str | bytes) -> str:
    return hashlib.sha256(text.encode("utf-8") if isinstance(text, str) else text).hexdigest()


def _code_digest(code: types.CodeType) -> str:
    """The code object's bytes, constants (nested code included) and names; no file or line numbers."""
    parts = [code.co_code, repr(code.co_names).encode(), repr(code.co_varnames).encode()]
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            parts.append(_code_digest(const).encode())
        elif isinstance(const, frozenset):  # its repr's order depends on the process's hash seed
            parts.append(repr(sorted(repr(c) for c in const)).encode())
        else:
            parts.append(repr(const).encode())
    return _sha(b"\0".join(parts))


def callable_content(fn: Any, _depth: int = 0) -> dict[str, Any]:
    """A callable as data: name, source digest, closure and defaults (see the module docstring)."""
    d = _depth + 1
    if isinstance(fn, functools.partial):
        return {"partial": callable_content(fn.func, d), "args": content(list(fn.args), d),
                "keywords": content(dict(fn.keywords), d)}
    target = inspect.unwrap(fn) if callable(fn) else fn
    if not isinstance(target, (types.FunctionType, types.MethodType, types.BuiltinFunctionType, type)):
        # a callable object: its class's code and its own attributes
        return {"object": callable_content(type(target), d),
                "state": content(dict(vars(target)), d) if hasattr(target, "__dict__") else repr(target)}
    name = f"{getattr(target, '__module__', '?')}.{getattr(target, '__qualname__', repr(target))}"
    out: dict[str, Any] = {"name": name}
    try:
        out["source_sha256"] = _sha(inspect.getsource(target))
    except (OSError, TypeError):  # no source file (exec'd, a REPL, a C function): the code object
        code = getattr(target, "__code__", None)
        out["code_sha256"] = _code_digest(code) if code is not None else _sha(repr(target))
    func = getattr(target, "__func__", target)
    cells = getattr(func, "__closure__", None) or ()
    free = getattr(getattr(func, "__code__", None), "co_freevars", ())
    if cells:
        out["closure"] = {var: content(_cell_value(cell), d) for var, cell in zip(free, cells, strict=False)}
    if getattr(func, "__defaults__", None):
        out["defaults"] = content(list(func.__defaults__), d)
    if getattr(func, "__kwdefaults__", None):
        out["kwdefaults"] = content(dict(func.__kwdefaults__), d)
    return out


def _cell_value(cell: Any) -> Any:
    try:
        return cell.cell_contents
    except ValueError:  # an empty cell
        return None


def content(obj: Any, _depth: int = 0) -> Any:
    """obj as nested plain data (dict, list, str, int, float, bool, None); see the module docstring."""
    if _depth > 20:
        return repr(obj)
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else repr(obj)
    if isinstance(obj, torch.Tensor):
        t = obj.detach().to("cpu", torch.float64).contiguous()
        if t.numel() > _LIST_UP_TO:
            return {"tensor_sha256": _sha(t.numpy().tobytes()), "shape": list(t.shape)}
        return {"tensor": content(t.tolist(), _depth + 1), "shape": list(t.shape)}
    if isinstance(obj, torch.dtype):
        return str(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        out: dict[str, Any] = {"type": f"{type(obj).__module__}.{type(obj).__qualname__}"}
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            if f.name not in _SKIP_FIELDS and not (f.name in _SKIP_WHEN_NONE and value is None):
                out[f.name] = content(value, _depth + 1)
        return out
    if isinstance(obj, dict):
        return {str(k): content(v, _depth + 1) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [content(v, _depth + 1) for v in obj]
    if isinstance(obj, types.ModuleType):
        return {"module": obj.__name__}
    if callable(obj):
        return callable_content(obj, _depth)
    return repr(obj)


def differences(a: Any, b: Any, path: str = "", limit: int = 8) -> list[str]:
    """Dotted paths (at most `limit`) where the plain data a and b differ, e.g. 'scenario.kc.offset'."""
    out: list[str] = []

    def walk(x: Any, y: Any, at: str) -> None:
        if len(out) >= limit or x == y:
            return
        if isinstance(x, dict) and isinstance(y, dict) and not ({"tensor", "tensor_sha256"} & (x.keys() | y.keys())):
            for key in list(x) + [k for k in y if k not in x]:
                walk(x.get(key), y.get(key), f"{at}.{key}" if at else str(key))
        else:
            out.append(at or "(whole)")

    walk(a, b, path)
    return out


def _short(value: Any) -> str:
    if isinstance(value, dict) and "tensor" in value:
        value = value["tensor"]
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def describe_differences(old: Any, new: Any, limit: int = 4) -> str:
    """'scenario.kc.offset ([4.0, 4.0, 6.5] -> [4.0, 4.0, 7.0]); settings.paths (4 -> 5)'."""
    parts = []
    for path in differences(old, new, limit=limit):
        x, y = old, new
        for key in path.split(".") if path != "(whole)" else []:
            x = x.get(key) if isinstance(x, dict) else None
            y = y.get(key) if isinstance(y, dict) else None
        parts.append(f"{path} ({_short(x)} -> {_short(y)})")
    return "; ".join(parts)
