"""Every exception the project defines derives from TivaHilError, those of the wire (protocols/)
from ProtocolError, and each keeps the builtin or library base its callers catch."""

from __future__ import annotations

import importlib
import inspect
import pkgutil

import can
import pytest

from protocols.errors import ProtocolError, TivaHilError

PACKAGES = ("protocols", "bridge", "patient_emulator", "controllers", "tiva_hil")
#: the base each class kept besides the root, so that an ``except`` of it still catches the class
KEPT_BASES: dict[type[BaseException], str] = {
    ValueError: "ProtocolError Ne1000RejectedError NonLoopbackHostError PumpError MonitorError "
    "EmulatorError CovariateError NmpcInputError InfusionError StudyError FaultSpecError",
    RuntimeError: "SdoReadError BootRefusedError PumpStateError",
    TimeoutError: "BisCommError Ne1000CommError",
    LookupError: "UnknownCobIdError",
    can.CanInitializationError: "HubStartError",
}


def _project_exceptions() -> dict[str, type[BaseException]]:
    """Every exception class defined in a module of the project, by qualified name."""
    found = {}
    for package in map(importlib.import_module, PACKAGES):
        walked = pkgutil.walk_packages(package.__path__, f"{package.__name__}.")
        for name in [package.__name__, *(info.name for info in walked)]:
            for cls in vars(importlib.import_module(name)).values():
                if (
                    inspect.isclass(cls)
                    and issubclass(cls, BaseException)
                    and cls.__module__ == name
                ):
                    found[f"{name}.{cls.__qualname__}"] = cls
    return found


EXCEPTIONS = _project_exceptions()


@pytest.mark.parametrize("name", sorted(EXCEPTIONS))
def test_every_exception_is_a_tiva_hil_error(name: str) -> None:
    cls = EXCEPTIONS[name]
    assert issubclass(cls, TivaHilError), f"{name} does not derive from TivaHilError"
    if name.startswith("protocols.") and cls is not TivaHilError:
        assert issubclass(cls, ProtocolError), f"{name} is of the wire, not a ProtocolError"


def test_the_classes_keep_their_builtin_bases() -> None:
    by_name = {cls.__name__: cls for cls in EXCEPTIONS.values()}  # a KeyError: the walk missed it
    for base, names in KEPT_BASES.items():
        for name in names.split():
            assert issubclass(by_name[name], base), f"{name} is no longer a {base.__name__}"
