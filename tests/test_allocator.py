"""systems/allocator.py: glibc keeps freed memory, so a forward pass re-uses its temporaries' pages."""

import subprocess
import sys

import pytest

CODE = """
import resource, sys, torch
from lapclip.systems.allocator import keep_freed_memory
ok = keep_freed_memory() if sys.argv[1] == "tuned" else False
from lapclip.diagrams.experiments.bench_segmenter import bench_cloud
from lapclip.systems.segmenter.networks import make_network
torch.set_num_threads(1)
net = make_network("ptnet", 7).eval()
net.use_native = False
x = torch.from_numpy(bench_cloud(4650)).unsqueeze(0)
with torch.inference_mode():
    for _ in range(3):
        net(x)
    r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(5):
        net(x)
    print(ok, (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0) / 5)
"""


def _faults(mode: str, env_extra: dict | None = None):
    import os

    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k != "LAPCLIP_KEEP_FREED_MEMORY"}
    env.update(env_extra or {})
    out = subprocess.run([sys.executable, "-c", CODE, mode], capture_output=True, text=True, env=env, timeout=120,
                         check=True).stdout.split()
    return out[0] == "True", float(out[1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_a_forward_pass_reuses_freed_memory():
    ok, tuned = _faults("tuned")
    assert ok
    _, default = _faults("default")
    assert tuned < 0.25 * default, (tuned, default)


def test_the_environment_wins():
    ok, _ = _faults("tuned", {"LAPCLIP_KEEP_FREED_MEMORY": "0"})
    assert not ok
