"""deepim-warp: DeepIM 6D object pose refinement with a warp-lang rasterizer (no OpenGL, no EGL).

Conventions (shared by every module): metres and radians; ``T_co`` object-to-camera ``(..., 4, 4)``;
OpenCV camera (x right, y down, z forward); pixel centres at integer coordinates; quaternions (w, x, y, z);
images ``(B, 3, H, W)`` in [0, 1], masks and depth ``(B, 1, H, W)``, depth 0 where empty.
"""

from deepim_warp import geometry, metrics, symmetry
from deepim_warp.bop import BopDataset, BopResult, read_bop_results, write_bop_results
from deepim_warp.checks import ShapeError
from deepim_warp.evaluate import draw_poses
from deepim_warp.mesh import Mesh, load_mesh
from deepim_warp.network import DeepIMNet, NetworkConfig, load_model, save_model
from deepim_warp.refine import RefineResult, refine
from deepim_warp.render import Light, RenderOutput, random_lights, render

__version__ = "0.1.0"

__all__ = [
    "BopDataset",
    "BopResult",
    "DeepIMNet",
    "Light",
    "Mesh",
    "NetworkConfig",
    "RefineResult",
    "RenderOutput",
    "ShapeError",
    "__version__",
    "draw_poses",
    "geometry",
    "load_mesh",
    "load_model",
    "metrics",
    "random_lights",
    "read_bop_results",
    "refine",
    "render",
    "save_model",
    "symmetry",
    "write_bop_results",
]
