"""shapespace core: the registration engine (no web code).

One module per concept; ``docs/ARCHITECTURE.md`` names each with its purpose. The entry
points a user needs: ``shape_space`` (train, load and explore a latent shape space),
``inference`` (fit a partial view), ``grasps`` (warp grasp poses), ``perception`` (depth
frames), ``evaluation`` (the paper's experiments) and ``physics`` (grasp trials in MuJoCo).
"""

__version__ = "0.1.0"
