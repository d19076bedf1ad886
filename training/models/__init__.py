"""Networks: the PPP-Net teacher (``teacher``) and its heads (``heads``)."""

from .teacher import PPPNet, build_model

__all__ = ["PPPNet", "build_model"]
