"""Small structured tetrahedral meshes for physics tests (no gmsh needed)."""

from __future__ import annotations

import numpy as np

# Six tets per hexahedron (Kuhn subdivision along the main diagonal): conforming across cells.
_KUHN = [(0, 1, 3, 7), (0, 3, 2, 7), (0, 2, 6, 7), (0, 6, 4, 7), (0, 4, 5, 7), (0, 5, 1, 7)]


def box_mesh(size=(0.1, 0.01, 0.01), cells=(20, 2, 2)):
    """Bar [0, Lx] x [0, Ly] x [0, Lz] m: vertices [N, 3] m, tets [M, 4] positively oriented."""
    nx, ny, nz = cells
    xs = [np.linspace(0, s, n + 1) for s, n in zip(size, cells, strict=True)]
    gx, gy, gz = np.meshgrid(*xs, indexing="ij")
    verts = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)

    def vid(i, j, k):
        return (i * (ny + 1) + j) * (nz + 1) + k

    tets = []
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                c = [vid(i + (b & 1), j + ((b >> 1) & 1), k + ((b >> 2) & 1)) for b in range(8)]
                tets += [[c[a] for a in t] for t in _KUHN]
    tets = np.array(tets, dtype=np.int64)
    x = verts[tets]
    det = np.linalg.det(np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=2))
    flip = det < 0
    tets[flip] = tets[flip][:, [0, 2, 1, 3]]
    return verts, tets
