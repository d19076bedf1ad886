"""Procedural mesh building blocks: revolved profiles, lofted rings, swept tubes, unions, crease normals.

All functions are deterministic (no randomness, fixed tessellation) and work in millimetres. A
"tube" here is a sequence of rings closed by two apex points, which covers bodies of revolution
(apexes on the axis), lofts (apexes at the ends of a handle or blade) and swept tubes; each is a
closed, consistently oriented genus-0 surface by construction. Pieces that overlap are merged with
manifold3d's exact boolean union, whose output is cleaned of zero-height (sliver) triangles.
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

DEFAULT_CREASE_DEG = 40.0  # dihedral angle above which an edge is shaded sharp (splits vertex normals)


def closed_tube(
    rings: np.ndarray, apex_start: np.ndarray, apex_end: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate rings joined in sequence and closed by a fan to an apex point at each end.

    Shape: rings (S, M, 3), apex_* (3,) -> vertices (2 + S*M, 3), faces (2*S*M, 3).
    Faces are oriented outward (positive signed volume) whatever the ring direction.
    """
    rings = np.asarray(rings, dtype=np.float64)
    S, M, _ = rings.shape
    V = np.concatenate(
        [np.asarray(apex_start, float)[None], np.asarray(apex_end, float)[None], rings.reshape(-1, 3)]
    )
    j = np.arange(M)
    jn = (j + 1) % M
    idx = lambda s, jj: 2 + s * M + jj  # noqa: E731
    faces = [np.stack([np.zeros(M, int), idx(0, jn), idx(0, j)], 1)]
    for s in range(S - 1):
        a, b, c, d = idx(s, j), idx(s, jn), idx(s + 1, jn), idx(s + 1, j)
        faces.append(np.stack([a, b, c], 1))
        faces.append(np.stack([a, c, d], 1))
    faces.append(np.stack([np.ones(M, int), idx(S - 1, j), idx(S - 1, jn)], 1))
    F = np.concatenate(faces).astype(np.int64)
    if signed_volume(V, F) < 0:
        F = F[:, ::-1].copy()
    return V, F


def signed_volume(V: np.ndarray, F: np.ndarray) -> float:
    """Divergence-theorem volume of a closed triangle surface (positive when faces point outward)."""
    t = V[F]
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)


def revolve(profile_rz: np.ndarray, segments: int) -> tuple[np.ndarray, np.ndarray]:
    """Body of revolution about +z from a profile polyline (r, z) that starts and ends on the axis.

    Shape: profile_rz (K, 2) with r[0] == r[-1] == 0 and r > 0 in between -> (V, F).
    A profile that runs up the outside and back down an inside wall gives a thick-walled vessel.
    """
    p = np.asarray(profile_rz, dtype=np.float64)
    if p[0, 0] != 0 or p[-1, 0] != 0 or np.any(p[1:-1, 0] <= 0):
        raise ValueError("profile must start and end on the axis (r = 0) and stay off it in between")
    if np.any(np.linalg.norm(np.diff(p, axis=0), axis=1) < 1e-6):
        raise ValueError("profile has repeated points")
    phi = 2 * np.pi * np.arange(segments) / segments
    r, z = p[1:-1, 0:1], p[1:-1, 1:2]
    rings = np.stack([r * np.cos(phi), r * np.sin(phi), np.broadcast_to(z, (len(z), segments))], axis=-1)
    return closed_tube(rings, [0, 0, p[0, 1]], [0, 0, p[-1, 1]])


def arc(center: tuple[float, float], radius: float, deg0: float, deg1: float, n: int) -> np.ndarray:
    """n + 1 points on a circular arc in a 2-D profile plane, angles in degrees. Shape: (n + 1, 2)."""
    a = np.radians(np.linspace(deg0, deg1, n + 1))
    return np.stack([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a)], 1)


def polyline(*parts) -> np.ndarray:
    """Concatenate point lists, dropping consecutive duplicates. Shape: -> (K, 2|3)."""
    pts = np.concatenate([np.atleast_2d(np.asarray(p, dtype=np.float64)) for p in parts])
    keep = np.ones(len(pts), bool)
    keep[1:] = np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9
    return pts[keep]


def resample_by_length(points: np.ndarray, count: int) -> np.ndarray:
    """``count`` points evenly spaced by arc length along a polyline. Shape: (K, D) -> (count, D)."""
    points = np.asarray(points, dtype=np.float64)
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    t = np.linspace(0, s[-1], count)
    return np.stack([np.interp(t, s, points[:, d]) for d in range(points.shape[1])], 1)


def superellipse(m: int, exponent: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit superellipse |c|^e + |s|^e = 1 sampled at m angles. Shape: -> (m,), (m,)."""
    u = 2 * np.pi * np.arange(m) / m
    c, s = np.cos(u), np.sin(u)
    k = 2.0 / exponent
    return np.sign(c) * np.abs(c) ** k, np.sign(s) * np.abs(s) ** k


def sweep_planar(
    path_xz: np.ndarray, half_w: np.ndarray, half_t: np.ndarray, m: int = 32, exponent: float = 2.0
):
    """Tube swept along a path in the x-z plane with an elliptic section (half_w along y, half_t in plane).

    Shape: path_xz (S, 2), half_w (S,), half_t (S,) -> (V, F). The ends are closed by flat fans
    (apex = section centre), meant to be buried inside the body the tube is united with.
    """
    P = np.stack([path_xz[:, 0], np.zeros(len(path_xz)), path_xz[:, 1]], 1)
    T = np.gradient(P, axis=0)
    T /= np.linalg.norm(T, axis=1, keepdims=True)
    B = np.array([0.0, 1.0, 0.0])
    N = np.cross(B, T)
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    cy, cn = superellipse(m, exponent)
    rings = (
        P[:, None, :]
        + (np.asarray(half_w)[:, None] * cy[None, :])[..., None] * B
        + (np.asarray(half_t)[:, None] * cn[None, :])[..., None] * N[:, None, :]
    )
    return closed_tube(rings, P[0], P[-1])


def union(parts: list[tuple[np.ndarray, np.ndarray]], minus: list[tuple[np.ndarray, np.ndarray]] = ()):
    """Exact boolean union of closed meshes, minus the union of ``minus`` (manifold3d).

    Shape: lists of (V, F) -> (V, F).
    """
    import manifold3d as m3d

    def solids(meshes):
        out = []
        for V, F in meshes:
            mesh = m3d.Mesh64(np.ascontiguousarray(V, np.float64), np.ascontiguousarray(F, np.uint64))
            s = m3d.Manifold(mesh)
            if s.status() != m3d.Error.NoError:
                raise ValueError(f"union: input part is not a closed manifold ({s.status()})")
            out.append(s)
        return out

    result = m3d.Manifold.batch_boolean(solids(parts), m3d.OpType.Add)
    if minus:
        result = result - m3d.Manifold.batch_boolean(solids(minus), m3d.OpType.Add)
    out = result.to_mesh64()
    V = np.asarray(out.vert_properties, np.float64)[:, :3].copy()
    # manifold3d's output tessellation changes between releases (4.0 leaves sliver triangles that 3.5
    # did not), so the result is cleaned here rather than trusted
    return remove_degenerate_faces(V, np.asarray(out.tri_verts, np.int64).copy())


DEGENERATE_HEIGHT = 1e-4  # a triangle lower than this (mesh units: 0.1 um for mm) over its longest edge


def remove_degenerate_faces(
    V: np.ndarray, F: np.ndarray, min_height: float = DEGENERATE_HEIGHT, max_iter: int = 1000
) -> tuple[np.ndarray, np.ndarray]:
    """Remove zero-height triangles from a closed, consistently oriented mesh, keeping it closed.

    A degenerate triangle is a *needle* (its shortest edge is below ``min_height``: the edge is
    collapsed to its midpoint, which deletes the two triangles sharing it) or a *cap* (three distinct,
    almost collinear vertices: its longest edge is flipped with the neighbouring triangle, which
    splits that neighbour in two through the cap's middle vertex). Both operations keep every edge
    shared by exactly two faces with opposite orientation, so watertightness, orientation and volume
    are preserved. Unreferenced vertices are dropped; the order of the others is kept.

    Shape: V (N, 3), F (K, 3) -> V' (N', 3), F' (K', 3).
    """
    V = np.asarray(V, np.float64).copy()
    F = np.asarray(F, np.int64).copy()
    for _ in range(max_iter):
        P = V[F]
        edge = np.linalg.norm(P[:, [1, 2, 0]] - P, axis=2)  # edge k joins corners k and k+1
        longest = edge.max(1)
        height = np.linalg.norm(np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), axis=1) / np.maximum(
            longest, 1e-300
        )
        bad = np.flatnonzero(height < min_height)
        if len(bad) == 0:
            break
        f = bad[np.argmin(height[bad])]
        k_short, k_long = int(np.argmin(edge[f])), int(np.argmax(edge[f]))
        if edge[f, k_short] < min_height:
            a, b = F[f, k_short], F[f, (k_short + 1) % 3]
            V[a] = 0.5 * (V[a] + V[b])
            F[F == b] = a
            F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 2] != F[:, 0])]
            continue
        a, b, c = F[f, k_long], F[f, (k_long + 1) % 3], F[f, (k_long + 2) % 3]  # c lies on edge a-b
        # the neighbour holds the directed edge b -> a: (b, a, d) up to rotation
        hit = np.flatnonzero(((F == b) & (np.roll(F, -1, axis=1) == a)).any(1))
        if len(hit) != 1:
            raise ValueError("remove_degenerate_faces: the mesh is not closed and consistently oriented")
        g = hit[0]
        d = int(F[g][(F[g] != a) & (F[g] != b)][0])
        if d == c or (((F == c) & (np.roll(F, -1, axis=1) == d)).any()):
            raise ValueError("remove_degenerate_faces: cannot flip a degenerate triangle (edge exists)")
        F[f] = (c, a, d)
        F[g] = (c, d, b)
    else:
        raise ValueError(f"remove_degenerate_faces: still degenerate after {max_iter} operations")
    used = np.zeros(len(V), bool)
    used[F.reshape(-1)] = True
    new_index = np.cumsum(used) - 1
    return V[used], new_index[F]


def crease_normals(V: np.ndarray, F: np.ndarray, crease_deg: float = DEFAULT_CREASE_DEG):
    """Split vertices along sharp edges and give each copy the angle-weighted normal of its smooth fan.

    Two corners of the same vertex share a copy when their faces are joined, around that vertex,
    through edges whose dihedral angle is below ``crease_deg``; a crease that fades out (a blade's
    edge rounding into its tip) therefore splits only where it is sharp.
    Shape: V (N, 3), F (K, 3) -> V' (N', 3), F' (K, 3), normals (N', 3) unit.
    """
    mesh = trimesh.Trimesh(V, F, process=False)
    F = np.asarray(F, np.int64)
    nf = len(F)
    adj = mesh.face_adjacency
    edges = mesh.face_adjacency_edges
    smooth = mesh.face_adjacency_angles < np.radians(crease_deg)
    adj, edges = adj[smooth], edges[smooth]

    def corner(faces, verts):
        k = np.argmax(F[faces] == verts[:, None], axis=1)
        return 3 * faces + k

    rows, cols = [], []
    for e in (0, 1):
        rows.append(corner(adj[:, 0], edges[:, e]))
        cols.append(corner(adj[:, 1], edges[:, e]))
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    g = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(3 * nf, 3 * nf))
    _, labels = connected_components(g, directed=False)
    # renumber copies in order of (original vertex, first corner) so the output order is stable
    corner_vertex = F.reshape(-1)
    first = np.full(labels.max() + 1, 3 * nf)
    np.minimum.at(first, labels, np.arange(3 * nf))
    order = np.lexsort((first, corner_vertex[first]))
    new_id = np.empty_like(order)
    new_id[order] = np.arange(len(order))
    F2 = new_id[labels].reshape(nf, 3)
    V2 = np.asarray(V, np.float64)[corner_vertex[first[order]]]
    w = (mesh.face_angles[:, :, None] * mesh.face_normals[:, None, :]).reshape(-1, 3)
    N2 = np.zeros_like(V2)
    np.add.at(N2, new_id[labels], w)
    N2 /= np.linalg.norm(N2, axis=1, keepdims=True)
    return V2, F2, N2


def finalize(
    V: np.ndarray, F: np.ndarray, crease_deg: float = DEFAULT_CREASE_DEG, center: bool = True
) -> trimesh.Trimesh:
    """Outward orientation, bounding-box centre at the origin, float32-exact vertices, crease normals.

    Vertices are rounded to float32 so that the PLY (float32) round-trips exactly and
    models_info computed here equals models_info computed from the file.
    Shape: (V, F) -> Trimesh with ``vertex_normals`` set (vertices duplicated along creases).
    """
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    if trimesh.Trimesh(V, F, process=False).is_watertight and signed_volume(V, F) < 0:
        F = F[:, ::-1].copy()  # only a closed surface has an inside to point away from
    if center:
        V = V - (V.min(axis=0) + V.max(axis=0)) / 2.0
    V = V.astype(np.float32).astype(np.float64)
    V2, F2, N2 = crease_normals(V, F, crease_deg)
    return trimesh.Trimesh(V2, F2, vertex_normals=N2, process=False)


def welded(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Copy with coincident vertices merged (ignoring normals): the closed solid behind a render mesh."""
    m = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), process=False)
    m.merge_vertices(merge_tex=True, merge_norm=True)
    return m
