"""NVIDIA Warp's ray cast over a mesh, for ``benchmarks/peers.py`` (imported only when Warp
is installed: Warp compiles a kernel from its defining module, which must import ``warp``)."""

import warp as wp


@wp.kernel
def cast_rays(mesh: wp.uint64, origins: wp.array(dtype=wp.vec3),
              directions: wp.array(dtype=wp.vec3), t_out: wp.array(dtype=float),
              face_out: wp.array(dtype=wp.int32), bary_out: wp.array(dtype=wp.vec2)):
    """The nearest hit of ray ``i``: its parameter (+inf if none), triangle and Warp's
    barycentrics ``(u, v)``, the weights of the triangle's first and second vertex."""
    i = wp.tid()
    query = wp.mesh_query_ray(mesh, origins[i], directions[i], 1.0e30)
    if query.result:
        t_out[i] = query.t
        face_out[i] = query.face
        bary_out[i] = wp.vec2(query.u, query.v)
    else:
        t_out[i] = wp.inf
        face_out[i] = 0
