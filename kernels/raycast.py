"""Warp kernel of the device-side depth camera: nearest hits of pinhole rays on per-world meshes.

One thread per (world, camera, pixel). Every world has one ``wp.Mesh`` (the concatenation of its
camera meshes; id 0 for a world with no triangles); every camera has one origin and a unit ray
direction per pixel, shared by all worlds. ``mesh_query_ray`` reports hits on both sides of a face,
as the numpy ray cast of :mod:`smdjax.observe` does.
"""

from __future__ import annotations

import warp as wp


@wp.kernel
def cast_rays(
    mesh_ids: wp.array[wp.uint64],
    origins: wp.array[wp.vec3],
    directions: wp.array2d[wp.vec3],
    max_distance: float,
    hit_t: wp.array3d[float],
    hit_face: wp.array3d[int],
    hit_u: wp.array3d[float],
    hit_v: wp.array3d[float],
):
    """Per (world, camera, pixel): ray parameter [m] (-1 on a miss), face (-1 on a miss) and the
    barycentric weights ``u``, ``v`` of the face's first and second vertex (third: ``1 - u - v``)."""
    w, c, p = wp.tid()
    hit_t[w, c, p] = -1.0
    hit_face[w, c, p] = -1
    mesh = mesh_ids[w]
    if mesh == wp.uint64(0):
        return
    query = wp.mesh_query_ray(mesh, origins[c], directions[c, p], max_distance)
    if query.result:
        hit_t[w, c, p] = query.t
        hit_face[w, c, p] = query.face
        hit_u[w, c, p] = query.u
        hit_v[w, c, p] = query.v
