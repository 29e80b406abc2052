"""GuidedVLA core: a faithful pi0 in plain PyTorch, GuidedVLA's guided heads, and the capture/intervention seam."""

__version__ = "0.1.0"
