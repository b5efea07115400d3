"""Mesh-file helpers of the tests."""

from pathlib import Path


def savemesh_to_msh22(src, dst):
    """A FreeFEM savemesh file rewritten in MSH 2.2, as edp/mesh_file.idp writes a mesh
    bamg refuses (same vertex, edge and triangle order; labels and regions as tags)."""
    lines = Path(src).read_text().split("\n")
    nv, nt, nbe = (int(v) for v in lines[0].split())
    verts, tris = lines[1:1 + nv], lines[1 + nv:1 + nv + nt]
    edges = lines[1 + nv + nt:1 + nv + nt + nbe]
    out = ["$MeshFormat", "2.2 0 8", "$EndMeshFormat", "$Nodes", str(nv)]
    out += [f"{i + 1} {v.split()[0]} {v.split()[1]} 0" for i, v in enumerate(verts)]
    out += ["$EndNodes", "$Elements", str(nbe + nt)]
    for i, e in enumerate(edges):
        a, b, lab = e.split()
        out.append(f"{i + 1} 1 2 {lab} {lab} {a} {b}")
    for k, t in enumerate(tris):
        a, b, c, reg = t.split()
        out.append(f"{nbe + k + 1} 2 2 {reg} {reg} {a} {b} {c}")
    Path(dst).write_text("\n".join(out + ["$EndElements", ""]))
