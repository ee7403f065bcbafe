import subprocess
import sys

CODE = """
import sys
from omgs_engine.config import OmgsConfig
from omgs_engine.system import SlamSystem
before = {m for m in ("torch._dynamo", "skimage.segmentation", "omgs_engine.tracking.classical.frontend")
          if m in sys.modules}
s = SlamSystem(OmgsConfig())
after = {m for m in ("torch._dynamo", "skimage.segmentation", "omgs_engine.tracking.classical.frontend")
         if m in sys.modules}
print(sorted(before), sorted(after))
s.close()
"""


def test_slam_system_imports_worker_modules_before_the_first_frame():
    # in a fresh interpreter: what the workers import lazily must be loaded by the constructor, not mid-stream
    out = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, check=True).stdout.strip()
    before, after = out.split("] [")
    assert "torch._dynamo" not in before
    assert all(m in after for m in ("torch._dynamo", "skimage.segmentation", "omgs_engine.tracking.classical.frontend"))
