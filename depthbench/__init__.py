"""depthbench: a tracked, configurable reproduction of a small monocular depth-estimation study."""

__version__ = "0.1.0"
