"""``python -m lapclip.systems.segmenter.native [--verbose]``: build ptnet's CPU kernels for this machine."""

import sys
import time

from lapclip.systems.segmenter.native import _library, build, build_dir


def main(argv: list[str]) -> int:
    folder = build_dir()
    if _library(folder) is not None and "--force" not in argv:
        print(f"ptnet kernels: built ({folder})")
        return 0
    t0 = time.perf_counter()
    print("ptnet kernels: building for this machine (about a minute) ...", flush=True)
    try:
        build(verbose="--verbose" in argv)
    except Exception as e:  # a compiler error is one line here; --verbose shows the compiler's output
        print(f"ptnet kernels: the build failed ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}); "
              f"the segmenter uses torch's operators", file=sys.stderr)
        return 1
    print(f"ptnet kernels: built in {time.perf_counter() - t0:.0f} s ({folder})")
    return 0


sys.exit(main(sys.argv[1:]))
