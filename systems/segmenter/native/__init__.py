"""ptnet's fused CPU kernels (ptnet_kernels.cpp): built once per machine, loaded when built, else torch's path.

On the 2-core machine a ptnet forward pass spends most of its time writing and re-reading (N, K, C)
neighbourhood tensors between torch operators; the kernels compute the serialized kNN's candidate search,
the neighbourhood max-pooling and the grouped vector attention per point instead
(docs/experiments/benchmarks.md has the figures). They serve inference on one cloud on the CPU
(PointTransformerNet.native); training and CUDA use the torch operators, which compute the same function
(tests/test_segmenter_native.py compares the two).

Building takes about a minute (g++ with torch's headers; ``make`` does it, or ``python -m
lapclip.systems.segmenter.native``) into ``$LAPCLIP_KERNELS_DIR`` (default ``~/.cache/lapclip/kernels``), in a
folder named by the source's hash, torch's version and the CPU (the build is tuned for the CPU it runs on).
At run time ``kernels()`` only loads an existing build: a missing one means torch's path, said once on the
log, never a build in the middle of a procedure. ``LAPCLIP_NATIVE_KERNELS=0`` turns them off.
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import logging
import os
import platform
import sys
from pathlib import Path

SOURCE = Path(__file__).with_name("ptnet_kernels.cpp")
NAME = "lapclip_ptnet_kernels"
CFLAGS = ["-O3", "-march=native", "-ffp-contract=off", "-fopenmp"]  # OpenMP: at::parallel_for's threads

log = logging.getLogger(__name__)
_loaded: dict = {}


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def build_dir() -> Path:
    """Where this source, torch and CPU's build lives."""
    import torch

    root = Path(os.environ.get("LAPCLIP_KERNELS_DIR") or Path.home() / ".cache" / "lapclip" / "kernels")
    key = hashlib.sha256(SOURCE.read_bytes() + " ".join(
        [torch.__version__, sys.version, _cpu_model(), *CFLAGS]).encode()).hexdigest()[:16]
    return root / key


def _library(folder: Path) -> Path | None:
    found = sorted(folder.glob(f"{NAME}*.so")) if folder.is_dir() else []
    return found[0] if found else None


def build(verbose: bool = False):
    """Compile the kernels for this machine (about a minute) and return the loaded module."""
    import torch.utils.cpp_extension as cpp

    folder = build_dir()
    folder.mkdir(parents=True, exist_ok=True)
    module = cpp.load(name=NAME, sources=[str(SOURCE)], extra_cflags=CFLAGS, extra_ldflags=["-fopenmp"],
                      build_directory=str(folder), verbose=verbose)
    _loaded["module"] = module
    return module


def kernels():
    """The built kernels' module, or None (not built, turned off, or not loadable: the reason is logged once)."""
    if "module" in _loaded:
        return _loaded["module"]
    module = None
    if os.environ.get("LAPCLIP_NATIVE_KERNELS", "1") == "0":
        reason = "turned off by LAPCLIP_NATIVE_KERNELS=0"
    else:
        import torch  # noqa: F401  (the library links against torch's, which must be loaded first)

        path = _library(build_dir())
        reason = None if path else ("not built for this machine (build them: python -m "
                                    "lapclip.systems.segmenter.native)")
        if path:
            try:
                loader = importlib.machinery.ExtensionFileLoader(NAME, str(path))
                spec = importlib.util.spec_from_file_location(NAME, str(path), loader=loader)
                module = importlib.util.module_from_spec(spec)
                loader.exec_module(module)
            except (ImportError, OSError) as e:
                module, reason = None, f"{path} does not load ({e})"
    if module is None:
        log.info("ptnet native kernels unused: %s; torch's operators compute the same", reason)
    _loaded["module"] = module
    return module
