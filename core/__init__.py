"""shapespace core: the registration engine (no web code).

Modules by concept: ``io`` (cloud/mesh files), ``sampling`` (ray-cast views, voxel filter,
perturbations), ``categories`` (procedural mug and drill), ``transforms`` (quaternions wxyz),
``cpd`` (Coherent Point Drift), ``shape_space`` (latent shape space), ``inference`` (fitting a
partial view), ``grasps`` (grasp poses and their warping), ``evaluation`` (the paper's experiments).
"""

__version__ = "0.1.0"
