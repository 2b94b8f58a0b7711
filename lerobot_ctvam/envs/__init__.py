"""Simulated suites for CT-VAM: the Fetch MuJoCo tasks (``--env.type=fetch``) and their scripted experts."""

import os
import sys

# The cameras render offscreen; on a headless Linux box only EGL can do that (GLFW needs a display).
# This must run before mujoco is first imported; an explicit MUJOCO_GL always wins.
if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")
