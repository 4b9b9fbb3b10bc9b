"""VGAIfO-SO: adversarial imitation from video with a state observer, and its baselines.

The core holds the algorithm alone (no Ray, Redis or Prometheus): envs and the fast renderer,
networks, pure loss/return/reward functions, PPO, the observer, the discriminators, TCN, the algorithm
registry, the config, demo files, evaluation and a serial trainer. The layers above it, each a package
of its own, import it and never the other way: vgaifoso_demonstrators (experts, dataset and video
imports), vgaifoso_experiments (sweep plans, run archives, statistics), vgaifoso_reporting (tables and
figures), vgaifoso_cli (the core commands) and services/ (the distributed runtime).
"""

import os as _os

# MuJoCo picks its GL backend when first imported; EGL renders headless on CPU (Mesa) and GPU alike.
_os.environ.setdefault("MUJOCO_GL", "egl")
if _os.environ["MUJOCO_GL"] == "egl":
    _os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

__version__ = "0.1.0"
