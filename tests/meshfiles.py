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


def msh22_to_savemesh(src, dst):
    """An MSH 2.2 file of edp/mesh_file.idp rewritten as FreeFEM's savemesh writes a mesh
    (the format of checkpoints and states in older runs): same vertex, triangle and edge
    order, 17 digits, vertex labels from the boundary edges (0 inside)."""
    lines = Path(src).read_text().split("\n")
    i = lines.index("$Nodes")
    nv = int(lines[i + 1])
    xy = [ln.split()[1:3] for ln in lines[i + 2:i + 2 + nv]]
    j = lines.index("$Elements")
    rows = [ln.split() for ln in lines[j + 2:j + 2 + int(lines[j + 1])]]
    edges = [(r[5], r[6], r[3]) for r in rows if r[1] == "1"]
    tris = [(r[5], r[6], r[7], r[3]) for r in rows if r[1] == "2"]
    vlab = ["0"] * nv
    for a, b, lab in edges:
        vlab[int(a) - 1] = vlab[int(b) - 1] = lab
    out = [f"{nv} {len(tris)} {len(edges)}"]
    out += [f"{x} {y} {lab}" for (x, y), lab in zip(xy, vlab)]
    out += [" ".join(t) for t in tris] + [" ".join(e) for e in edges]
    Path(dst).write_text("\n".join(out + [""]))
