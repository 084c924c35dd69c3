"""egopose_pl: xR-EgoPose (Tome et al., ICCV 2019) egocentric 3D pose estimation with PyTorch Lightning."""

__version__ = "0.1.0"
