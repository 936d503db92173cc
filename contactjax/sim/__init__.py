"""contactjax.sim: the MJX pusher scene and its batched, randomized rollouts.

Modules: `scene` (build_scene, Scene, GeomInfo: the MJCF builder and the sim -> render contract),
`controls` (OU and scripted approach-and-push control plans), `rollout` (simulate, Trajectories,
status flags, the force/torque contact label, one frame's step), `facts` (SceneFacts: a scene's
static facts for traced code, e.g. the control env), `shapes` (compound objects: parts, mass
properties, MJX's collision pairs), `decompose` (convex parts of non-convex meshes, CoACD,
cached on disk). Datasets on disk are `contactjax.data`'s.
Import the modules directly (`from contactjax.sim.rollout import simulate`); this package file
imports nothing so that `contactjax.sim.scene` stays light for the renderer.
"""
