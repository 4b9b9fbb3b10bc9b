"""VGAIfO-SO: adversarial imitation from video with a state observer, and its baselines.

The core holds the algorithm alone (no Ray, Redis or Prometheus): envs and the fast renderer,
networks, pure loss/return/reward functions, PPO, the observer, the discriminators, TCN, demo files,
experts, evaluation and a serial trainer.
"""

import os as _os

# MuJoCo picks its GL backend when first imported; EGL renders headless on CPU (Mesa) and GPU alike.
_os.environ.setdefault("MUJOCO_GL", "egl")
if _os.environ["MUJOCO_GL"] == "egl":
    _os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

__version__ = "0.1.0"
