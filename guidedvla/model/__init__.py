"""pi0 in plain PyTorch plus GuidedVLA's guided heads."""

from guidedvla.model.pi0 import ForwardOutput, Pi0Model, PrefixCache

__all__ = ["ForwardOutput", "Pi0Model", "PrefixCache"]
