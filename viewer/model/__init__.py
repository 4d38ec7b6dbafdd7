"""Plain data: meshes, cameras, transfer functions. NumPy only; no GL, no UI, no OpenCL."""

from viewer.model.camera import Camera
from viewer.model.mesh import TetMesh
from viewer.model.transfer import TransferFunction

__all__ = ["Camera", "TetMesh", "TransferFunction"]
