"""The relief as the triangle mesh ``render(method="mesh")`` draws, for ray-tracing peers.

``benchmarks/peers.py`` hands this mesh to exact peers (Mitsuba 3, Open3D) so that they and
reliefops do the same work: the same triangles, one ray per pixel centre, the colour fetched
at the hit's texel coordinates.  The helpers here are shared by every peer, so the peers
differ only in the ray cast:

- :func:`relief_mesh`: world vertices, triangles, per-vertex texel coordinates and the
  front-facing normals of reliefops' mesh (the texel vertex grid of
  ``reliefops.ops.prewarp.texel_vertex_grid``, split by ``reliefops.ops.raster.cell_diagonals``,
  placed by ``ReliefFrame``'s ``X = origin + (u / W) u_axis + (v / H) v_axis + d height``);
- :func:`pixel_rays`: one ray per pixel centre (OpenCV: centres at integers), the camera
  centre and ``R^T K^-1 (x, y, 1)``, whose ray parameter is the camera depth;
- :func:`finish_hits`: from a cast's ``(t, triangle, barycentrics)`` to reliefops' outputs
  (depth, coverage, colour), back-facing hits dropped as ``mesh`` culls them;
- :func:`brute_force_cast`: an every-ray-against-every-triangle NumPy intersection, the
  reference that tests this module (``tests/test_benchmark_helpers.py``) without any peer.

Not a benchmark script (the leading underscore keeps ``run_all.py`` from running it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from reliefops.ops import fetch as _fetch
from reliefops.ops.prewarp import texel_vertex_grid
from reliefops.ops.raster import cell_diagonals


@dataclass
class ReliefMesh:
    """The triangles of one relief texture in the world (float64, NumPy).

    Attributes:
        vertices: ``(N, 3)`` world points of the texel vertex grid, row-major over the
            ``(H + 2) x (W + 2)`` grid (texel centres plus the ring on the quad's border).
        triangles: ``(M, 3)`` int32 vertex indices, in reliefops' vertex order per cell.
        texel_coords: ``(N, 2)`` each vertex's source ``(u, v)`` in texels (``u`` first).
        front_normals: ``(M, 3)`` each triangle's normal, oriented to the relief's front
            side (the side ``height`` points to): a hit is front-facing when the ray
            direction has a negative dot product with it.
        texture_size: ``(H, W)`` of the texture, in texels.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    texel_coords: np.ndarray
    front_normals: np.ndarray
    texture_size: tuple[int, int]


def relief_mesh(tex, frame) -> ReliefMesh:
    """The two-triangles-per-cell mesh ``render(tex, frame, cam, method="mesh")`` rasterises.

    The vertex grid and the diagonal of each cell come from reliefops' own functions (the
    triangulation is the texture's, independent of the camera), so the mesh is the one the
    ``mesh`` method draws by construction; what this adds is the world placement and the
    vertex order of the two triangles (``_cell_triangle`` of
    ``reliefops/engines/mesh_cpu.py``), which the agreement with ``mesh`` checks.

    Args:
        tex: a ``ReliefTexture`` of batch 1, without lateral ``offset`` (the mesh engine
            moves vertices by it; the peers here do not).
        frame: a ``ReliefFrame`` of batch 1.

    Returns:
        the :class:`ReliefMesh`; triangles with an invalid vertex (outside the texture's
        mask) are left out, as ``mesh`` leaves them out.
    """
    if tex.batch != 1 or frame.batch != 1:
        raise ValueError(f"relief_mesh: expected a texture and a frame of batch 1, but got "
                         f"{tex.batch} and {frame.batch}")
    if tex.offset is not None:
        raise ValueError("relief_mesh: textures with a lateral offset are not supported")
    height, width = tex.size
    coords, disp, valid = texel_vertex_grid(tex)
    along_ad = cell_diagonals(disp, valid)[0].numpy()  # (Hv - 1, Wv - 1)
    u = coords[0, 0].double().numpy()
    v = coords[0, 1].double().numpy()
    d = disp[0, 0].double().numpy()
    ok = valid[0, 0].numpy()
    origin, u_axis, v_axis, up = (x.reshape(-1, 3)[0].double().numpy() for x in
                                  (frame.origin, frame.u_axis, frame.v_axis, frame.height))
    grid_rows, grid_cols = u.shape
    vertices = (origin + (u / width)[..., None] * u_axis + (v / height)[..., None] * v_axis
                + d[..., None] * up).reshape(-1, 3)
    texel_coords = np.stack([u, v], axis=-1).reshape(-1, 2)

    # Corners A = v[i, j], B = v[i, j+1], C = v[i+1, j], D = v[i+1, j+1] of every cell, as
    # flat vertex indices; reliefops' two triangles per cell (cell_diagonals' docstring):
    # along A-D (A, B, D), (A, D, C); along B-C (A, B, C), (D, C, B).
    index = np.arange(grid_rows * grid_cols, dtype=np.int64).reshape(grid_rows, grid_cols)
    a, b = index[:-1, :-1], index[:-1, 1:]
    c, dd = index[1:, :-1], index[1:, 1:]
    first = np.where(along_ad[..., None], np.stack([a, b, dd], -1), np.stack([a, b, c], -1))
    second = np.where(along_ad[..., None], np.stack([a, dd, c], -1), np.stack([dd, c, b], -1))
    # Triangle 2 * cell + k, the order mesh_cpu numbers them in.
    triangles = np.stack([first, second], axis=2).reshape(-1, 3)
    valid_flat = ok.reshape(-1)
    triangles = triangles[valid_flat[triangles].all(axis=1)].astype(np.int32)

    p0, p1, p2 = (vertices[triangles[:, k]] for k in range(3))
    normals = np.cross(p1 - p0, p2 - p0)
    # Every triangle above winds like the flat quad's (A, B, C), whose normal is
    # u_axis x v_axis: flip it to the side `height` points to.
    if np.dot(np.cross(u_axis, v_axis), up) < 0:
        normals = -normals
    return ReliefMesh(vertices, triangles, texel_coords, normals, (height, width))


def pixel_rays(cam) -> tuple[torch.Tensor, torch.Tensor]:
    """One ray per pixel centre of every view of ``cam``.

    Returns:
        ``(origins, directions)``, each ``(B, h * w, 3)`` in the camera's dtype, rows in
        row-major pixel order; directions are ``R^T K^-1 (x, y, 1)`` (pixel centres at
        integers), not normalised: a ray parameter ``t`` is the camera depth of its point.
    """
    rays = _fetch.pixel_rays(cam)  # (B, 3, h, w)
    batch = rays.shape[0]
    directions = rays.reshape(batch, 3, -1).transpose(1, 2)
    origins = cam.center.to(rays.dtype).reshape(batch, 1, 3).expand_as(directions)
    return origins, directions


@dataclass
class Hits:
    """A cast's answer for ``B`` views of ``h x w`` pixels, as torch tensors.

    Attributes:
        t: ``(B, h, w)`` ray parameter of the nearest hit (+inf where none).
        triangle: ``(B, h, w)`` int64 triangle index (any value where no hit).
        barycentric: ``(B, h, w, 2)`` the weights ``(b1, b2)`` of the triangle's second and
            third vertex (the hit is ``(1 - b1 - b2) p0 + b1 p1 + b2 p2``).
    """

    t: torch.Tensor
    triangle: torch.Tensor
    barycentric: torch.Tensor


class HitFinisher:
    """From a cast's :class:`Hits` to what ``render(method="mesh")`` returns.

    Built once per mesh (the per-triangle tables as tensors), then called per cast: the
    shared, timed tail of every peer's pipeline.  The tables are 1-D, one per component
    (``u`` of the first vertex and its two edges, likewise ``v`` and the front normal),
    because a 1-D ``index_select`` is several times faster than gathering rows of an
    ``(M, 3, 2)`` table and summing over a length-3 axis (13.8 -> about 3 ms per 256x256
    view): a slow tail would bill the peers for this module's code.
    """

    def __init__(self, mesh: ReliefMesh, dtype: torch.dtype = torch.float32):
        self.dtype = dtype
        tri = mesh.triangles.astype(np.int64)
        height, width = mesh.texture_size
        # The grid_sample (align_corners=False) coordinates of each vertex: x = 2 u / W - 1,
        # so the interpolated hit is already the sampling grid (no per-pixel rescale).
        grid = mesh.texel_coords / np.array([width / 2.0, height / 2.0]) - 1.0
        first, second, third = (grid[tri[:, k]] for k in range(3))

        def table(values):
            return torch.from_numpy(np.ascontiguousarray(values)).to(dtype)

        self.grid_tables = [(table(first[:, c]), table(second[:, c] - first[:, c]),
                             table(third[:, c] - first[:, c])) for c in range(2)]
        self.normal_tables = [table(mesh.front_normals[:, c]) for c in range(3)]

    def __call__(self, hits: Hits, directions: torch.Tensor, color: torch.Tensor
                 ) -> dict[str, torch.Tensor]:
        """Depth, coverage, texel coordinates and colour of every pixel.

        Args:
            hits: the cast's nearest hits, ``B`` views of ``h x w``.
            directions: ``(B, h * w, 3)`` the rays cast (:func:`pixel_rays`), for the facing.
            color: ``(1, C, H, W)`` the texture's colour, fetched bilinearly at the hits'
                texel coordinates (``reliefops.ops.fetch``'s convention: ``grid_sample``,
                border padding).

        Returns:
            dict with ``depth`` ``(B, 1, h, w)`` (+inf where empty), ``mask``
            ``(B, 1, h, w)``, ``coords`` ``(B, 2, h, w)`` (texels, 0 where empty) and
            ``color`` ``(B, C, h, w)`` (0 where empty), like ``render(method="mesh")``.
        """
        batch, rows, cols = hits.t.shape
        hit = torch.isfinite(hits.t).reshape(-1)
        triangle = hits.triangle.reshape(-1).to(torch.int64)
        index = torch.where(hit, triangle, torch.zeros_like(triangle))
        rays = directions.reshape(-1, 3).to(self.dtype)
        # A ray that first meets a triangle's back (the relief's underside at the quad's
        # border, seen from outside) would meet no front face after it on a height field
        # seen from its front side: `mesh` culls back faces, so that pixel is empty.
        facing = torch.zeros_like(rays[:, 0])
        for c, normal in enumerate(self.normal_tables):
            facing.addcmul_(normal.index_select(0, index), rays[:, c])
        mask = hit & (facing < 0)
        b1 = hits.barycentric[..., 0].reshape(-1).to(self.dtype)
        b2 = hits.barycentric[..., 1].reshape(-1).to(self.dtype)
        grid = torch.empty(batch * rows * cols, 2, dtype=self.dtype)
        for c, (base, edge1, edge2) in enumerate(self.grid_tables):
            value = base.index_select(0, index)
            value.addcmul_(edge1.index_select(0, index), b1)
            value.addcmul_(edge2.index_select(0, index), b2)
            grid[:, c] = value
        grid = grid.reshape(batch, rows, cols, 2)
        mask = mask.reshape(batch, 1, rows, cols)
        image = color.to(self.dtype).expand(batch, -1, -1, -1)
        colour = torch.nn.functional.grid_sample(image, grid, mode="bilinear",
                                                 padding_mode="border", align_corners=False)
        colour = colour * mask
        height, width = color.shape[-2:]
        coords = (grid.permute(0, 3, 1, 2) + 1.0) * torch.tensor(
            [width / 2.0, height / 2.0], dtype=self.dtype).reshape(1, 2, 1, 1)
        coords = torch.where(mask, coords, torch.zeros_like(coords))
        depth = torch.where(mask, hits.t[:, None].to(self.dtype),
                            torch.full_like(mask, float("inf"), dtype=self.dtype))
        return {"depth": depth, "mask": mask, "coords": coords, "color": colour}


def brute_force_cast(mesh: ReliefMesh, origins: np.ndarray, directions: np.ndarray,
                     rows: int, cols: int) -> Hits:
    """Every ray against every triangle (Moeller-Trumbore in float64): the nearest hit.

    Quadratic in size; for tests on tiny scenes only.

    Args:
        mesh: the triangles.
        origins, directions: ``(B, rows * cols, 3)`` rays.
        rows, cols: the view's size.

    Returns:
        :class:`Hits` (float64).
    """
    p0, p1, p2 = (mesh.vertices[mesh.triangles[:, k]] for k in range(3))  # (M, 3)
    e1, e2 = p1 - p0, p2 - p0
    o = np.asarray(origins, np.float64)[:, :, None, :]  # (B, R, 1, 3)
    d = np.asarray(directions, np.float64)[:, :, None, :]
    pvec = np.cross(d, e2)
    det = (e1 * pvec).sum(-1)
    safe = np.where(det != 0, det, 1.0)
    tvec = o - p0
    b1 = (tvec * pvec).sum(-1) / safe
    qvec = np.cross(tvec, e1)
    b2 = (d * qvec).sum(-1) / safe
    t = (e2 * qvec).sum(-1) / safe
    inside = (det != 0) & (b1 >= 0) & (b2 >= 0) & (b1 + b2 <= 1) & (t > 0)
    t = np.where(inside, t, np.inf)
    nearest = t.argmin(-1)  # (B, R)
    pick = nearest[..., None]
    batch = t.shape[0]
    shape = (batch, rows, cols)
    return Hits(t=torch.from_numpy(np.take_along_axis(t, pick, -1)[..., 0].reshape(shape)),
                triangle=torch.from_numpy(nearest.reshape(shape)),
                barycentric=torch.from_numpy(np.stack(
                    [np.take_along_axis(b1, pick, -1)[..., 0],
                     np.take_along_axis(b2, pick, -1)[..., 0]], -1).reshape(*shape, 2)))
