"""Pure, batched ops: one file per step of relief texture mapping.

- :mod:`.prewarp`  pre-warp constants, pre-warped coordinates, offset maps (mesh / two_pass / splat)
- :mod:`.fetch`    view rays through the base plane, offset-texture fetch (torch / opencv)
- :mod:`.shading`  normals and lighting
- :mod:`.cubemap`  direction <-> face lookup, sampling, layouts, reflection
- :mod:`.depth`    per-pixel depth, window depth, z-compositing
"""
