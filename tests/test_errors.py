"""One error base: every exception class scenemark defines is a ScenemarkError."""

from __future__ import annotations

import importlib
import inspect
import pkgutil

import annotator
import server.runs
import server.web
import store
from annotator.core.errors import ScenemarkError, UserError


def defined_error_classes() -> list[type]:
    modules = ["server.cli"]
    for package in (annotator, store, server.runs, server.web):
        modules += [m.name for m in pkgutil.walk_packages(package.__path__, package.__name__ + ".")]
    found = []
    for name in modules:
        module = importlib.import_module(name)
        found += [c for _, c in inspect.getmembers(module, inspect.isclass)
                  if issubclass(c, BaseException) and c.__module__ == name]
    return found


def test_every_error_class_is_a_scenemark_error() -> None:
    classes = defined_error_classes()
    assert len(classes) >= 25
    assert [c.__qualname__ for c in classes if not issubclass(c, ScenemarkError)] == []


def test_user_errors_are_value_errors_and_programming_errors_are_not_user_errors() -> None:
    from annotator.formats.common import FormatError
    from annotator.media.framecache import FrameIndexError
    from annotator.method.evaluation import EvaluationError
    from server.runs.pipeline import PipelineError

    assert issubclass(UserError, ValueError) and issubclass(PipelineError, UserError)
    for bug in (FormatError, FrameIndexError, EvaluationError):
        assert issubclass(bug, ValueError) and not issubclass(bug, UserError)
