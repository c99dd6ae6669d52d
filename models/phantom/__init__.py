"""Procedural and user phantoms: anatomy meshes and vessel centrelines in the phantom frame P.

- ``build_phantom(seed, kind, out_dir=None)``: a random phantom (lapclip.models.phantom.builder).
- ``load_phantom(dir)`` / ``write_phantom(phantom, dir)``: the phantom directory format
  (docs/architecture.md "User phantoms"; lapclip.models.phantom.phantom; README.md here).
- ``add_bench_items(phantom, ...)``: RCM ring, grasper and placed clips for a user phantom.
- ``lapclip.models.phantom.scene.AddPhantomGeometry``: register a phantom with a SceneGraph.
- Centreline geometry (arc lengths, projection, resampling, the 60 mm target length) is
  ``lapclip.systems.geometry``.
- ``lapclip phantom --seed S --kind phantom --out DIR`` writes a phantom directory.
"""

from lapclip.models.phantom.builder import GENERATOR_VERSION, add_bench_items, build_phantom
from lapclip.models.phantom.config import PhantomBuilderConfig
from lapclip.models.phantom.mesh import MeshError, TriMesh
from lapclip.models.phantom.parts import clip_mesh, placed_clip_pose
from lapclip.models.phantom.phantom import (
                                            MESH_KEY_CLASS,
                                            MESH_KEYS,
                                            Phantom,
                                            PhantomError,
                                            PlacedClip,
                                            Vessel,
                                            load_phantom,
                                            write_phantom,
)

__all__ = ["GENERATOR_VERSION", "MESH_KEYS", "MESH_KEY_CLASS", "MeshError", "Phantom", "PhantomBuilderConfig",
           "PhantomError", "PlacedClip", "TriMesh", "Vessel", "add_bench_items", "build_phantom", "clip_mesh",
           "load_phantom", "placed_clip_pose", "write_phantom"]
