"""shapespace core: the registration engine (numpy/scipy/trimesh; no web code).

Packages by concept, lowest layer first (``docs/ARCHITECTURE.md``):

- ``data``: point-cloud and mesh files, views sampled from meshes, grasp annotations,
  procedural categories;
- ``registration``: Coherent Point Drift, rigid and non-rigid;
- ``space``: the latent shape space: ``ShapeModel``, training, model folders;
- ``grasping``: grasps warped through the deformation field, physics trials in MuJoCo;
- ``fit``: latent + pose from a partial view (``infer``), and its verdict;
- ``perception``: depth cameras, segmentation, depth frame -> fit -> grasps;
- ``robot``: ROS 1/2 bags and MCAP recordings, the tf tree, tracking, result MCAP files;
- ``evaluation``: the paper's experiments and the grasp trials.

Loose modules hold what every layer uses: ``errors``, ``transforms``, ``executors``,
``metrics``. An import of a module of the old flat layout (``shapespace.core.inference``)
fails with the new place in its message (``_moved``).
"""

from shapespace.core import _moved

__version__ = "0.1.0"

_moved.install()
