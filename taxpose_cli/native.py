"""Importing wheels that load native libraries (open3d, pybullet, fcl, ompl), with a one-line error.

A wheel whose shared library needs a system package that is missing (open3d needs Debian's
``libusb-1.0-0``) fails at import with an ``ImportError`` or ``OSError`` deep inside the package.
:func:`import_native` turns that into a :class:`TaxposeError` that says what needed the module, which
library is missing and the command that installs it, e.g.::

    error: reading mug.ply needs open3d, which cannot load: libusb-1.0.so.0 missing (apt-get install -y libusb-1.0-0)
"""

from __future__ import annotations

import importlib
import re
from types import ModuleType

from taxpose_cli.errors import TaxposeError

# shared libraries that the project's wheels load and pip cannot bring -> the Debian package that has them
DEBIAN_PACKAGES = {
    "libusb-1.0.so.0": "libusb-1.0-0",
    "libGL.so.1": "libgl1",
    "libEGL.so.1": "libegl1",
    "libgomp.so.1": "libgomp1",
    "libX11.so.6": "libx11-6",
}
# the pip distribution that provides an importable module, where the names differ
PIP_NAMES = {"fcl": "python-fcl", "skimage": "scikit-image"}

_MISSING_LIB = re.compile(r"([\w.+-]+\.so[\w.]*): cannot open shared object file")


def describe_import_failure(module: str, err: BaseException) -> str:
    """Why ``module`` cannot load and how to fix it, in a few words (no newline)."""
    text = str(err)
    found = _MISSING_LIB.search(text)
    if found:
        lib = found.group(1)
        pkg = DEBIAN_PACKAGES.get(lib)
        fix = f"apt-get install -y {pkg}" if pkg else "install the system package that provides it"
        return f"{lib} missing ({fix})"
    if isinstance(err, ModuleNotFoundError) and err.name and err.name.split(".")[0] == module.split(".")[0]:
        return f"it is not installed (pip install {PIP_NAMES.get(module.split('.')[0], module.split('.')[0])})"
    first = text.strip().splitlines()[0] if text.strip() else type(err).__name__
    return f"{type(err).__name__}: {first}"


def import_native(module: str, purpose: str) -> ModuleType:
    """Import ``module``; if it cannot load, raise a one-line TaxposeError saying that ``purpose`` needs it.

    ``purpose`` reads as the start of a sentence: "reading mug.ply", "collision checking".
    """
    try:
        return importlib.import_module(module)
    except (ImportError, OSError) as err:
        raise TaxposeError(
            None, f"{purpose} needs {module.split('.')[0]}, which cannot load: {describe_import_failure(module, err)}"
        ) from None
