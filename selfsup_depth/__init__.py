"""selfsup_depth: reusable self-supervised monocular depth components for endoscopy."""

__version__ = "0.1.0"

__all__ = ["__version__"]
