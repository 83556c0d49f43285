"""Loading a user's code named ``"package.module:attribute"``: the one loader of both registries
(``control/registry.py`` for follower laws, ``estimator/registry.py`` for filters).

Dependency-free (the standard library only), so that both pure packages can use it.
"""

from __future__ import annotations

import importlib
import inspect
import re
from typing import Any

_DOTTED = r"[A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)*"
PLUGIN = re.compile(rf"^{_DOTTED}:{_DOTTED}$")  # "package.module:factory"
NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")  # a name registered from Python


class PluginError(ValueError):
    """A plug-in that cannot be imported or has the wrong shape (one line naming it)."""


def is_plugin(spec: object) -> bool:
    """Whether ``spec`` has the ``package.module:attribute`` form."""
    return isinstance(spec, str) and bool(PLUGIN.match(spec))


def load_object(spec: str, what: str) -> Any:
    """The object named ``package.module:attribute`` (``attribute`` may be dotted: ``Class.method``).

    Raises
    ------
    PluginError
        Naming ``what`` (``"estimator"``, ``"control law"``) and the spec: a malformed spec, a module that cannot
        be imported (with the import error's reason), an attribute the module lacks.
    """
    if not is_plugin(spec):
        raise PluginError(f"{what} plug-in {spec!r}: expected 'package.module:factory'")
    module_name, _, attribute = spec.partition(":")
    try:
        target: Any = importlib.import_module(module_name)
    except ImportError as err:
        raise PluginError(f"{what} plug-in {spec!r}: cannot import module {module_name!r} ({err})") from None
    for part in attribute.split("."):
        if not hasattr(target, part):
            raise PluginError(f"{what} plug-in {spec!r}: module {module_name!r} has no attribute {attribute!r}")
        target = getattr(target, part)
    return target


def check_callable(factory: Any, spec: str, what: str, arguments: tuple[Any, ...], shape: str) -> None:
    """Refuse (PluginError, one line) a factory that cannot be called with ``arguments`` positionally;
    ``shape`` says what it should take, for the message (``"(context)"``)."""
    if not callable(factory):
        raise PluginError(f"{what} {spec!r}: expected a callable factory, got {type(factory).__name__}")
    try:
        signature = inspect.signature(factory)
    except (TypeError, ValueError):  # a builtin without a signature: taken on trust
        return
    try:
        signature.bind(*arguments)
    except TypeError:
        raise PluginError(f"{what} {spec!r}: its signature {signature} does not take {shape}") from None


def importable_name(obj: Any) -> str | None:
    """``module:qualname`` by which a worker process can import ``obj`` again, or None (a lambda, a local
    function, something defined in ``__main__``)."""
    module, qualname = getattr(obj, "__module__", None), getattr(obj, "__qualname__", None)
    if not module or not qualname or module == "__main__" or "<" in qualname:
        return None
    spec = f"{module}:{qualname}"
    try:
        return spec if load_object(spec, "") is obj else None
    except PluginError:
        return None
