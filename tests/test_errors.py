"""One base exception per package: every exception class that `protocol`, `storage` or `server`
defines derives from its package's base, so a caller can catch all of a package's refusals and
nothing else (a stray `KeyError` is never taken for "not found")."""

from __future__ import annotations

import importlib
import inspect
import pkgutil

import pytest
from sqlalchemy.exc import IntegrityError

from protocol.errors import ProtocolError
from server.errors import ServerError
from storage.db import Database
from storage.errors import StorageError

# (package, its base, how many exception classes it defines at least: the walk finds them all)
PACKAGES = [
    ("protocol", ProtocolError, 4),
    ("storage", StorageError, 9),
    ("server", ServerError, 7),
]


def _exception_classes(package: str) -> list[type[BaseException]]:
    found = []
    root = importlib.import_module(package)
    names = [package, *(i.name for i in pkgutil.walk_packages(root.__path__, package + "."))]
    for name in names:
        module = importlib.import_module(name)
        found += [
            cls
            for _, cls in inspect.getmembers(module, inspect.isclass)
            if issubclass(cls, BaseException) and cls.__module__ == name
        ]
    return found


@pytest.mark.parametrize("package,base,at_least", PACKAGES, ids=[p[0] for p in PACKAGES])
def test_every_exception_a_package_defines_derives_from_its_base(package, base, at_least):
    classes = _exception_classes(package)
    assert len(classes) >= at_least, classes
    strays = [f"{c.__module__}.{c.__qualname__}" for c in classes if not issubclass(c, base)]
    assert strays == [], f"derive these from {base.__module__}.{base.__name__}"


def test_the_packages_bases_are_distinct_so_a_catch_means_one_package():
    for (_, a, _), (_, b, _) in zip(PACKAGES, PACKAGES[1:] + PACKAGES[:1]):
        assert not issubclass(a, b) and not issubclass(b, a)


def test_a_secret_row_the_database_refuses_raises_the_databases_error_not_an_assertion():
    """`set_secret_once` takes an IntegrityError for a lost race only when the other process's
    row is there; otherwise the database's refusal stands (it was an `assert` once)."""
    db = Database("sqlite://")
    try:
        assert db.set_secret_once(key="k", value="first") == "first"
        assert db.set_secret_once(key="k", value="second") == "first"
        with pytest.raises(IntegrityError):
            db.set_secret_once(key="other", value=None)  # NOT NULL: no race to lose
        assert db.get_secret(key="other") is None
    finally:
        db.close()
