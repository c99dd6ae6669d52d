"""The native kernels for the tests that compare them with the Python path: built here when `make` has not
(about a minute), a skip where they cannot be (no C++ compiler or ninja: the Python path runs there)."""

import shutil

import pytest

from lapclip.systems import native


def native_kernels_or_skip():
    module = native.kernels()
    if module is None:
        if shutil.which("c++") is None or shutil.which("ninja") is None:
            pytest.skip("no C++ compiler or ninja: the native kernels cannot be built here")
        native._loaded.clear()
        module = native.build()
    return module
