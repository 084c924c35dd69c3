"""egopose_pl: xR-EgoPose (Tome et al., ICCV 2019) egocentric 3D pose estimation with PyTorch Lightning."""

__version__ = "0.1.0"


def __getattr__(name: str):
    """`egopose_pl.from_pretrained` (inference.model), imported on first use: the command line starts without torch."""
    if name == "from_pretrained":
        from .inference.model import from_pretrained

        return from_pretrained
    raise AttributeError(f"module 'egopose_pl' has no attribute {name!r}")
