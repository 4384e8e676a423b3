"""The PointWeave model (§3 of the paper): ``PointWeave``, its ``PointSet`` and ``RenderOutput``.

backbone.py   §3.1 multi-view depth network (DepthSplat-style) and the point features q_j
points.py     §3.1 lifting on the stride-4 grid, the b_j / A_j heads, the PointSet container
knn.py        §3.2 exact K nearest points by projection (cKDTree on CPU, chunked torch on GPU)
attention.py  §3.2 ray frame, g and h (eq. 1), γ, f_θ, u_θ, background slot, z_i (eq. 2), cues
retrieval.py  §3.3 context colours at x_i = o_i + d̂_i d_i, validity, occlusion
decoder.py    §3.3 φ_Z, φ_W (eq. 3) and the NAFNet-style decoder
stages.py     the render's stages: project → knn → attention → retrieval → cues → decode
pointweave.py encode() and render(), the loop around the stages
describe.py   a preset's sizes and parameter counts (``pointweave info``)
"""

from .describe import describe_preset
from .points import PointSet
from .pointweave import NUM_CUES, PointWeave, RenderOutput

__all__ = ["PointWeave", "PointSet", "RenderOutput", "NUM_CUES", "describe_preset"]
