"""Procedural and user phantoms: anatomy meshes and vessel centrelines in the phantom frame P.

- ``build_phantom(seed, kind, out_dir=None)``: a random phantom (lapclip.models.phantom.builder).
- ``load_phantom(dir)`` / ``write_phantom(phantom, dir)``: the phantom directory format
  (docs/architecture.md "User phantoms"; lapclip.models.phantom.phantom; README.md here).
- ``add_bench_items(phantom, ...)``: RCM ring, grasper and placed clips for a user phantom.
- ``lapclip.models.phantom.scene.AddPhantomGeometry``: register a phantom with a SceneGraph.
- ``lapclip phantom --seed S --kind phantom --out DIR`` writes a phantom directory.
"""

from lapclip.models.phantom.builder import (
                                            GENERATOR_VERSION,
                                            add_bench_items,
                                            build_phantom,
                                            clip_mesh,
                                            placed_clip_pose,
)
from lapclip.models.phantom.config import PhantomBuilderConfig
from lapclip.models.phantom.mesh import MeshError, TriMesh
from lapclip.models.phantom.phantom import (
                                            MESH_KEY_CLASS,
                                            MESH_KEYS,
                                            TARGET_HALF_LENGTH,
                                            Phantom,
                                            PhantomError,
                                            PlacedClip,
                                            Vessel,
                                            arclength_middle,
                                            centreline_arclength,
                                            load_phantom,
                                            point_at_arclength,
                                            project_to_centreline,
                                            write_phantom,
)

__all__ = ["GENERATOR_VERSION", "MESH_KEYS", "MESH_KEY_CLASS", "TARGET_HALF_LENGTH", "MeshError", "Phantom",
           "PhantomBuilderConfig", "PhantomError", "PlacedClip", "TriMesh", "Vessel", "add_bench_items",
           "arclength_middle", "build_phantom", "centreline_arclength", "clip_mesh", "load_phantom",
           "placed_clip_pose", "point_at_arclength", "project_to_centreline", "write_phantom"]
