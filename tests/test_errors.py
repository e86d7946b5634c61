"""One error root: every exception class vlswarm defines derives from protocol.errors.VlswarmError."""

from __future__ import annotations

import importlib
import inspect
import pkgutil

import pytest

from protocol.errors import VlswarmError

PACKAGES = ("protocol", "onboard", "gcs", "sitl")


def _our_exceptions() -> list[type[BaseException]]:
    found = []
    for pkg in PACKAGES:
        root = importlib.import_module(pkg)
        for info in pkgutil.walk_packages(root.__path__, f"{pkg}."):
            mod = importlib.import_module(info.name)
            for _, obj in inspect.getmembers(mod, inspect.isclass):
                if issubclass(obj, BaseException) and obj.__module__ == info.name:
                    found.append(obj)
    return found


EXCEPTIONS = _our_exceptions()


def test_there_are_some() -> None:
    assert len(EXCEPTIONS) >= 10


@pytest.mark.parametrize("exc", EXCEPTIONS, ids=[f"{e.__module__}.{e.__name__}" for e in EXCEPTIONS])
def test_derives_from_the_root(exc: type[BaseException]) -> None:
    assert issubclass(exc, VlswarmError), f"{exc.__module__}.{exc.__name__} is not a VlswarmError"
