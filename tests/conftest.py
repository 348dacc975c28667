import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
# the perception tests import their shared scene as `tests.mujoco_scene`
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
