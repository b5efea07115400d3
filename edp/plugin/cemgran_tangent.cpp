// cemgran_tangent.cpp -- the loading's P2 tangent assembled into an existing matrix.
//
// The loading program assembles the tangent of every Newton iteration of a hard step
// (vTangent of edp/mechanics.idp: int2d(Th, qft = qf2pT) of TangentDensity, P2 vector
// field, twelve P1dc coefficient fields T11 ... T34). FreeFEM's generic varf takes
// 2.3-2.6 CPU-s for it on the paper mesh (121k triangles; benchmarks/bench_tangent.py):
// its element loop evaluates the expression tree at every quadrature point for every pair
// of basis functions. The same sum written out here takes 0.1. The matrix is not built anew: its pattern
// (FreeFEM's own assembly of vTangent, once per mesh topology) is kept, and the values are
// written in place, in the entries' own order, so that the factorisation's analysis
// (MUMPSREUSE) stays valid.
//
// FreeFEM use:
//   load "cemgran_tangent"
//   int[int] tanDof(12 * Th.nt);          // Vh(k, i) for every triangle k and local dof i
//   int[int] tanPos(1);
//   tangentPositions(Kt, tanDof, tanPos)  // where each element entry sits in Kt (0: all found)
//   tangentAssemble(Kt, Th, tanDof, tanPos, Tall)
//       // Kt's values = the int2d of TangentDensity (Tall: T11[], T12[], ..., T34[] one
//       // after the other, P1dc dofs); returns the number of entries written, or -1 when
//       // tanPos no longer matches Kt (the caller finds the positions again)
//   tangentAdd(Kt, Kb)                    // Kt += Kb, for a Kb whose entries are all in Kt
//                                         // (the boundary terms); -1 when one is not
//   tangentSignature(Th)                  // a checksum of the triangles' vertices
//   tangentGradient(Th, tanDof, u[], g)   // g: the P2 field's gradient, 4 P1dc fields
//                                         // (du1/dx, du1/dy, du2/dx, du2/dy)
//   tangentInternal(Th, tanDof, s, r)     // r := int over qf2pT of sigma : grad w, s: the
//                                         // stress (sxx, syy, sxy) as 3 P1dc fields
// The gradient and the internal force replace FreeFEM's interpolation of dx(u) into P1dc
// (0.28 CPU-s for the four on the paper mesh) and its linear form of Sdot (0.27 CPU-s),
// both once every Newton iteration.
//
// Conventions checked against FreeFEM by edp/verify_tangent.edp: Vh = [P2, P2] has local
// dofs a + 6 c (node a of the scalar P2 element, component c); P2's nodes are the three
// vertices, then the midpoints of edges 0, 1, 2 (edge i opposite vertex i); a P1dc field's
// dofs are 3 k + i, vertex i's; qf2pT is FreeFEM's QuadratureFormular_T_2 (reference
// coordinates (x, y): lambda1 = x, lambda2 = y); P1dc's points are shrunk (SHRINK below).
//
// Built by cemgran.freefem.build_plugin (needs libfreefem++-dev and g++):
// cemgran-build: -O2

//ff-c++-LIBRARY-dep:
//ff-c++-cpp-dep:

#include <iostream>
#include <vector>
#include <cstdint>
using namespace std;

#include "ff++.hpp"
#include "AFunction_ext.hpp"

typedef Matrice_Creuse<double> MatrixFF;
typedef HashMatrix<int, double> HMat;
typedef const Mesh *pmeshFF;

namespace {

const int NODES = 6, LOCAL = 12, ENTRIES = LOCAL * LOCAL;

// FreeFEM's P1dc is Lagrange at the vertices shrunk towards the centroid by 1 %: dof i is
// the field's value at (1 - s) vertex_i + s centroid, and its basis function is
// (lambda_i - s/3) / (1 - s) (checked by verify_tangent.edp on fields that vary).
const double SHRINK = 0.01;

// A P1dc field of dofs f[0..2] at the point of barycentric coordinates l.
inline double P1dcAt(const double *f, const double l[3]) {
  const double a = 1. / (1. - SHRINK), b = SHRINK / 3.;
  return a * (f[0] * (l[0] - b) + f[1] * (l[1] - b) + f[2] * (l[2] - b));
}

// Triangle K's barycentric gradients G and area; At: the P2 basis' gradients at the
// point of barycentric coordinates l.
struct P2Grad {
  R2 G[3];
  double area;
  explicit P2Grad(const Triangle &K) {
    const R2 P[3] = {K[0], K[1], K[2]};
    area = K.area;
    for (int i = 0; i < 3; ++i) {
      const R2 &a = P[(i + 1) % 3], &b = P[(i + 2) % 3];
      G[i] = R2(a.y - b.y, b.x - a.x) / (2. * area);
    }
  }
  void At(const double l[3], R2 dphi[NODES]) const {
    for (int i = 0; i < 3; ++i) {
      dphi[i] = G[i] * (4. * l[i] - 1.);
      int i1 = (i + 1) % 3, i2 = (i + 2) % 3;
      dphi[3 + i] = (G[i1] * l[i2] + G[i2] * l[i1]) * 4.;
    }
  }
};

HMat *HashOf(MatrixFF *const &m, const char *who) {
  HMat *A = m ? m->pHM() : nullptr;
  if (!A) throw ErrorExec(who, 1);
  return A;
}

// Where every element entry (row: test dof, column: trial dof) is in A; 0 when all were
// found, else the number missing (their positions are set to -1).
long Positions(MatrixFF *const &m, KN<long> *const &dof, KN<long> *const &pos) {
  HMat *A = HashOf(m, "tangentPositions: no matrix");
  long ne = dof->N() / LOCAL;
  if (ne * LOCAL != dof->N()) throw ErrorExec("tangentPositions: dof array not 12 per triangle", 1);
  pos->resize(ne * ENTRIES);
  long missing = 0;
  for (long k = 0; k < ne; ++k) {
    const long *d = &(*dof)[k * LOCAL];
    long *p = &(*pos)[k * ENTRIES];
    for (int r = 0; r < LOCAL; ++r)
      for (int c = 0; c < LOCAL; ++c) {
        size_t e = A->find((int)d[r], (int)d[c]);
        if (e == HMat::empty) { p[r * LOCAL + c] = -1; ++missing; }
        else p[r * LOCAL + c] = (long)e;
      }
  }
  return missing;
}

// Do the positions still point at the entries they were found for?
bool PositionsHold(const HMat &A, const KN<long> &dof, const KN<long> &pos, long ne) {
  if (pos.N() != ne * ENTRIES) return false;
  for (long k = 0; k < ne; ++k) {
    const long *d = &dof[k * LOCAL];
    const long *p = &pos[k * ENTRIES];
    for (int r = 0; r < LOCAL; ++r)
      for (int c = 0; c < LOCAL; ++c) {
        long e = p[r * LOCAL + c];
        if (e < 0 || (size_t)e >= A.nnz || A.i[e] != d[r] || A.j[e] != d[c]) return false;
      }
  }
  return true;
}

// A's values := sum over triangles and qf2pT points of w * e(test)^T T g(trial), where
// g = (dx u1, dy u1, dx u2, dy u2), e = (dx w1, dy w2, dy w1 + dx w2) and T the 3 x 4
// matrix of the coefficient fields (TangentDensity of edp/mechanics.idp).
long Assemble(MatrixFF *const &m, pmeshFF const &pTh, KN<long> *const &dof,
              KN<long> *const &pos, KN<double> *const &Tall) {
  HMat *A = HashOf(m, "tangentAssemble: no matrix");
  const Mesh &Th = *pTh;
  long ne = Th.nt;
  if (A->half) throw ErrorExec("tangentAssemble: a symmetric (half) matrix", 1);
  if (dof->N() != ne * LOCAL) throw ErrorExec("tangentAssemble: dof array not of this mesh", 1);
  long nq = 3 * ne;
  if (Tall->N() != 12 * nq) throw ErrorExec("tangentAssemble: coefficients not 12 P1dc fields", 1);
  if (!PositionsHold(*A, *dof, *pos, ne)) return -1;

  const QuadratureFormular &qf = QuadratureFormular_T_2;
  const double *T = &(*Tall)[0];
  std::fill(A->aij, A->aij + A->nnz, 0.);
  double ke[ENTRIES];
  for (long k = 0; k < ne; ++k) {
    P2Grad B(Th[k]);
    std::fill(ke, ke + ENTRIES, 0.);
    for (int q = 0; q < qf.n; ++q) {
      double l[3] = {1. - qf[q].x - qf[q].y, qf[q].x, qf[q].y};
      double w = qf[q].a * B.area;
      R2 dphi[NODES];
      B.At(l, dphi);
      double t[12];   // T11 T12 T13 T14 T21 ... T34 at the point (P1dc, linear)
      for (int f = 0; f < 12; ++f) {
        const double *tf = T + (size_t)f * nq + 3 * k;
        t[f] = w * P1dcAt(tf, l);
      }
      // trial (node b, component c): g = (dphi_b, 0) or (0, dphi_b); T g = s (3 values)
      for (int cb = 0; cb < 2; ++cb)
        for (int b = 0; b < NODES; ++b) {
          double gx = dphi[b].x, gy = dphi[b].y;
          double s0, s1, s2;
          if (cb == 0) { s0 = t[0] * gx + t[1] * gy; s1 = t[4] * gx + t[5] * gy; s2 = t[8] * gx + t[9] * gy; }
          else { s0 = t[2] * gx + t[3] * gy; s1 = t[6] * gx + t[7] * gy; s2 = t[10] * gx + t[11] * gy; }
          int col = b + NODES * cb;
          // test (node a): component 1 e = (dx, 0, dy), component 2 e = (0, dy, dx)
          for (int a = 0; a < NODES; ++a) {
            double ex = dphi[a].x, ey = dphi[a].y;
            ke[a * LOCAL + col] += ex * s0 + ey * s2;
            ke[(a + NODES) * LOCAL + col] += ey * s1 + ex * s2;
          }
        }
    }
    const long *p = &(*pos)[k * ENTRIES];
    for (int e = 0; e < ENTRIES; ++e) A->aij[p[e]] += ke[e];
  }
  A->re_do_numerics = 1;
  return ne * ENTRIES;
}

// A += B where every entry of B is in A's pattern (-1 and A unchanged otherwise).
long AddInto(MatrixFF *const &m, MatrixFF *const &mb) {
  HMat *A = HashOf(m, "tangentAdd: no matrix");
  HMat *B = HashOf(mb, "tangentAdd: no second matrix");
  if (A->n != B->n || A->m != B->m || A->half != B->half || A->fortran != B->fortran)
    throw ErrorExec("tangentAdd: matrices of different shapes", 1);
  vector<size_t> at(B->nnz);
  for (size_t e = 0; e < B->nnz; ++e) {
    at[e] = A->find(B->i[e], B->j[e]);
    if (at[e] == HMat::empty) return -1;
  }
  for (size_t e = 0; e < B->nnz; ++e) A->aij[at[e]] += B->aij[e];
  A->re_do_numerics = 1;
  return (long)B->nnz;
}

// The dof map is of this mesh, and every dof it names is within an array of size n.
void CheckMap(const Mesh &Th, const KN<long> &dof, long n, const char *who) {
  if (dof.N() != (long)Th.nt * LOCAL) throw ErrorExec(who, 1);
  for (long e = 0; e < dof.N(); ++e)
    if (dof[e] < 0 || dof[e] >= n) throw ErrorExec(who, 1);
}

// The gradient of the P2 field u (Vh's dof array) as four P1dc fields one after the other
// (du1/dx, du1/dy, du2/dx, du2/dy: each triangle's linear gradient at P1dc's points, as
// FreeFEM's interpolation Dh g = dx(u1) gives it).
long Gradient(pmeshFF const &pTh, KN<long> *const &dof, KN<double> *const &u,
              KN<double> *const &g) {
  const Mesh &Th = *pTh;
  CheckMap(Th, *dof, u->N(), "tangentGradient: dof array not of this mesh and field");
  long nq = 3L * Th.nt;
  g->resize(4 * nq);
  const double o = SHRINK / 3., v = 1. - SHRINK + o;
  const double vert[3][3] = {{v, o, o}, {o, v, o}, {o, o, v}};
  for (long k = 0; k < Th.nt; ++k) {
    P2Grad B(Th[k]);
    const long *d = &(*dof)[k * LOCAL];
    for (int i = 0; i < 3; ++i) {
      R2 dphi[NODES];
      B.At(vert[i], dphi);
      double a11 = 0., a12 = 0., a21 = 0., a22 = 0.;
      for (int a = 0; a < NODES; ++a) {
        double v1 = (*u)[d[a]], v2 = (*u)[d[a + NODES]];
        a11 += v1 * dphi[a].x; a12 += v1 * dphi[a].y;
        a21 += v2 * dphi[a].x; a22 += v2 * dphi[a].y;
      }
      long e = 3 * k + i;
      (*g)[e] = a11; (*g)[nq + e] = a12; (*g)[2 * nq + e] = a21; (*g)[3 * nq + e] = a22;
    }
  }
  return nq;
}

// The internal force r (Vh's dof array) := int over qf2pT of sigma : grad w, for the
// stress s = (sxx, syy, sxy) as three P1dc fields one after the other (Sdot of
// edp/mechanics.idp).
long Internal(pmeshFF const &pTh, KN<long> *const &dof, KN<double> *const &s,
              KN<double> *const &r) {
  const Mesh &Th = *pTh;
  CheckMap(Th, *dof, r->N(), "tangentInternal: dof array not of this mesh and vector");
  long nq = 3L * Th.nt;
  if (s->N() != 3 * nq) throw ErrorExec("tangentInternal: stress not 3 P1dc fields", 1);
  *r = 0.;
  const QuadratureFormular &qf = QuadratureFormular_T_2;
  for (long k = 0; k < Th.nt; ++k) {
    P2Grad B(Th[k]);
    const long *d = &(*dof)[k * LOCAL];
    double re[LOCAL] = {0.};
    for (int q = 0; q < qf.n; ++q) {
      double l[3] = {1. - qf[q].x - qf[q].y, qf[q].x, qf[q].y};
      double w = qf[q].a * B.area;
      double sig[3];
      for (int f = 0; f < 3; ++f) {
        const double *sf = &(*s)[f * nq + 3 * k];
        sig[f] = w * P1dcAt(sf, l);
      }
      R2 dphi[NODES];
      B.At(l, dphi);
      for (int a = 0; a < NODES; ++a) {
        re[a] += sig[0] * dphi[a].x + sig[2] * dphi[a].y;
        re[a + NODES] += sig[1] * dphi[a].y + sig[2] * dphi[a].x;
      }
    }
    for (int a = 0; a < LOCAL; ++a) (*r)[d[a]] += re[a];
  }
  return nq;
}

// A checksum (FNV-1a) of the mesh's sizes and triangles (vertex numbers, in order): equal
// for the same topology; after an erosion or a re-mesh (the dof numbering with
// it) equal only by a 64-bit hash collision.
double Signature(pmeshFF const &pTh) {
  const Mesh &Th = *pTh;
  uint64_t h = 1469598103934665603ULL;
  h ^= (uint64_t)Th.nv; h *= 1099511628211ULL;
  h ^= (uint64_t)Th.nt; h *= 1099511628211ULL;
  for (int k = 0; k < Th.nt; ++k)
    for (int i = 0; i < 3; ++i) {
      h ^= (uint64_t)Th(k, i) + 1;
      h *= 1099511628211ULL;
    }
  return (double)(h >> 12);   // exact in a double (52 bits)
}

}  // namespace

static void Load_Init() {
  Global.Add("tangentPositions", "(",
             new OneOperator3_<long, MatrixFF *, KN<long> *, KN<long> *>(Positions));
  Global.Add("tangentAssemble", "(",
             new OneOperator5_<long, MatrixFF *, pmeshFF, KN<long> *, KN<long> *, KN<double> *>(Assemble));
  Global.Add("tangentAdd", "(", new OneOperator2_<long, MatrixFF *, MatrixFF *>(AddInto));
  Global.Add("tangentSignature", "(", new OneOperator1_<double, pmeshFF>(Signature));
  Global.Add("tangentGradient", "(",
             new OneOperator4_<long, pmeshFF, KN<long> *, KN<double> *, KN<double> *>(Gradient));
  Global.Add("tangentInternal", "(",
             new OneOperator4_<long, pmeshFF, KN<long> *, KN<double> *, KN<double> *>(Internal));
}

LOADFUNC(Load_Init)
