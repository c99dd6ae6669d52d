"""``python -m lapclip.systems.native [--verbose] [--force]``: build lapclip's native kernels for this machine."""

import sys
import time

from lapclip.systems.native import _library, build, build_dir


def main(argv: list[str]) -> int:
    folder = build_dir()
    if _library(folder) is not None and "--force" not in argv:
        print(f"native kernels: built ({folder})")
        return 0
    t0 = time.perf_counter()
    print("native kernels: building for this machine (about a minute) ...", flush=True)
    try:
        build(verbose="--verbose" in argv)
    except Exception as e:  # a compiler error is one line here; --verbose shows the compiler's output
        print(f"native kernels: the build failed ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}); "
              f"the Python path runs instead", file=sys.stderr)
        return 1
    print(f"native kernels: built in {time.perf_counter() - t0:.0f} s ({folder})")
    return 0


sys.exit(main(sys.argv[1:]))
