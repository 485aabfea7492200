"""characterdesign: computational design of actuated deformable characters.

Implements Skouras et al., "Computational Design of Actuated Deformable Characters",
ACM Trans. Graph. 32(4), 2013. See README.md for the workflow.
"""

__version__ = "0.3.14"

__all__ = ["__version__"]
