"""One exception base: every error class of the project derives from `shared.errors.ExoError`
(issue 36), beside the built-in class that says its kind."""

from __future__ import annotations

import ast
import builtins
from pathlib import Path

from shared.errors import ExoError

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("shared", "services", "bridge_can", "recorder", "exo", "bench")
BUILTIN_ERRORS = {n for n, v in vars(builtins).items() if isinstance(v, type) and issubclass(v, BaseException)}


def _error_classes() -> dict[str, tuple[str, list[str]]]:
    """Class name -> (file, base names) for every class of the project that derives from an exception."""
    classes: dict[str, tuple[str, list[str]]] = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.ClassDef):
                    bases = [b.id if isinstance(b, ast.Name) else b.attr for b in node.bases
                             if isinstance(b, ast.Name | ast.Attribute)]
                    classes[node.name] = (str(path.relative_to(ROOT)), bases)

    def is_error(name: str, seen: frozenset[str] = frozenset()) -> bool:
        if name in BUILTIN_ERRORS or name == "ExoError":
            return True
        return name in classes and name not in seen and any(is_error(b, seen | {name}) for b in classes[name][1])
    return {n: c for n, c in classes.items() if n != "ExoError" and is_error(n)}


def test_every_project_error_derives_from_exo_error() -> None:
    errors = _error_classes()
    assert len(errors) >= 20, sorted(errors)  # the walk found them (21 at the time of writing)

    def reaches_base(name: str) -> bool:
        return name == "ExoError" or (name in errors and any(reaches_base(b) for b in errors[name][1]))
    stray = {n: f for n, (f, _b) in errors.items() if not reaches_base(n)}
    assert not stray, f"errors outside the project's base (derive them from shared.errors.ExoError): {stray}"


def test_the_built_in_kind_is_kept() -> None:
    from exo.boundary import UserError
    from shared.config import ConfigError
    from shared.messages import PayloadError
    from shared.security import SecurityError

    assert issubclass(PayloadError, ValueError) and issubclass(PayloadError, ExoError)
    assert issubclass(SecurityError, ConfigError) and issubclass(SecurityError, ExoError)
    assert str(UserError("empty file", "x.mcap")) == "empty file (x.mcap)"
