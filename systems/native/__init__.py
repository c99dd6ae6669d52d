"""lapclip's C++ kernels of its hot loops: built once per machine, loaded when built, else the Python path.

- ``ptnet_kernels.cpp``: ptnet's inference on the CPU (the serialized kNN's candidate search, the neighbourhood
  max-pooling, the grouped vector attention, relu(residual + LayerNorm)), where a forward pass spends most of
  its time writing and re-reading (N, K, C) neighbourhood tensors between torch operators
  (PointTransformerNet.native; training and CUDA use the torch operators, which compute the same function:
  tests/test_segmenter_native.py);
- ``rcm_kernels.cpp``: the planner's batched damped Newton (rcm/fastkin.py solve_poses), whose numpy version
  is one operator at a time over (N, 7, 7) stacks of a few tens of rows (tests/test_rcm_native.py);
- ``tracker_kernels.cpp``: the RCM controller's 1 kHz tracking step (rcm/controller.py), the plan's reference,
  the kinematics and the QP (solved exactly by an active set; OSQP where that does not settle) in one call
  (tests/test_rcm_native_step.py);
- ``cloud_kernels.cpp``: preprocessing's passes over the raw capture (pointcloud/preprocess.py: the crop and
  pre-voxel grid, the flying-pixel test's neighbour search, the table plane's least-squares steps) and the
  simulated camera's (pointcloud/noise.py incidence_cosine, camera.py depth_to_points: numpy's values bit for bit);
- ``geometry_kernels.cpp``: the graph steps of geometry.py (order_along_curve's spanning-tree path,
  gap_components) on one vessel's few hundred points, where scipy.sparse's set-up was most of their time;
- ``chain_math.h``: the small dense helpers both RCM kernels use (the joint chain, 4 x 4 products, the solve);
- ``module.cpp``: the one Python module binding them all.

docs/experiments/benchmarks.md has the figures. Building takes about a minute (g++ and ninja with torch's
headers; ``make`` does it, or ``python -m lapclip.systems.native``) into ``$LAPCLIP_KERNELS_DIR`` (default
``~/.cache/lapclip/kernels``), in a folder named by the sources' hash, torch's version and the CPU (the build is
tuned for the CPU it runs on). At run time ``kernels()`` only loads an existing build: a missing one means the
Python path, said once as a warning on the log, never a build in the middle of a procedure.
``LAPCLIP_NATIVE_KERNELS=0`` turns them off.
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

SOURCES = [Path(__file__).with_name(name) for name in ("module.cpp", "cloud_kernels.cpp", "geometry_kernels.cpp",
                                                         "ptnet_kernels.cpp", "rcm_kernels.cpp",
                                                         "tracker_kernels.cpp")]
HEADERS = [Path(__file__).with_name("chain_math.h")]  # shared by the RCM kernels (part of the build's key)
NAME = "lapclip_native_kernels"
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
    """Where the build of these sources, torch and CPU lives."""
    import torch

    root = Path(os.environ.get("LAPCLIP_KERNELS_DIR") or Path.home() / ".cache" / "lapclip" / "kernels")
    key = hashlib.sha256(b"".join(p.read_bytes() for p in SOURCES + HEADERS) + " ".join(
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
    module = cpp.load(name=NAME, sources=[str(p) for p in SOURCES], extra_cflags=CFLAGS, extra_ldflags=["-fopenmp"],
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
                                    "lapclip.systems.native)")
        if path:
            try:
                loader = importlib.machinery.ExtensionFileLoader(NAME, str(path))
                spec = importlib.util.spec_from_file_location(NAME, str(path), loader=loader)
                module = importlib.util.module_from_spec(spec)
                loader.exec_module(module)
            except (ImportError, OSError) as e:
                module, reason = None, f"{path} does not load ({e})"
    if module is None:  # the user's choice is news to nobody; a missing build is (it runs 1.5-3x slower)
        (log.info if reason.startswith("turned off") else log.warning)(
            "native kernels unused: %s; the Python path computes the same, slower", reason)
    _loaded["module"] = module
    return module
