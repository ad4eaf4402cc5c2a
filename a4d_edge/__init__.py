"""a4d-edge: A4D affordance reasoning on CPU-only robots.

Heavy libraries (torch, open_clip, sklearn, pybullet) are imported lazily inside the
modules that need them, so ``import a4d_edge`` stays light enough for a robot.
"""

__version__ = "0.1.0"
