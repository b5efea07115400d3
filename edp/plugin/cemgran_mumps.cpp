// cemgran_mumps.cpp -- a sequential MUMPS solver for FreeFEM that keeps its analysis.
//
// The loading program factorises a new tangent several times a load step (262 times on
// the paper preset), always of the same size and, between mesh changes, with the same
// entries in the same order. FreeFEM's MUMPS_seq plugin makes a new MUMPS instance for
// every matrix, so each factorisation pays again for
//   - the heap sort of the matrix into CSR (HashMatrix::CSR; 11.4M entries on the paper
//     mesh, about 5 s; MUMPS takes its entries in any order, the sort only serves the copy),
//   - MUMPS's analysis (the SCOTCH ordering and symbolic factorisation, about 2.6 s),
// against 1.6 s for the numerical factorisation itself.
//
// This solver ("MUMPSREUSE") shares one MUMPS instance in the process. A matrix whose
// entries (rows and columns, in order) are those of the last analysis is factorised
// numerically only (JOB=2); any other matrix is analysed first (JOB=1). The entries are
// passed in the matrix's own order, never sorted. Each solver keeps its own copy of the
// entries, so a solve with a matrix whose factors were replaced by another's factorises
// it again (never a solve with the wrong factors).
//
// FreeFEM use (after load "MUMPS_seq", which initialises the sequential MPI stub):
//   load "cemgran_mumps"
//   set(A, solver = "MUMPSREUSE");       // or A = varf(Vh, Vh, solver = "MUMPSREUSE")
//   x = A^-1 * b;
//   mumpsReuseAnalyses(), mumpsReuseFactorisations(): counts for the run's report.
//
// Built by cemgran.freefem.build_plugin (needs libfreefem++-dev, libmumps-seq-dev, g++):
// cemgran-build: -I/usr/include/mumps_seq -ldmumps_seq

//ff-c++-LIBRARY-dep: mumps_seq blas libseq fc pthread
//ff-c++-cpp-dep:

#include <iostream>
#include <vector>
#include <cstring>
#include <algorithm>
using namespace std;

#include "ff++.hpp"
#include "mumps_seq/mpi.h"
#include "dmumps_c.h"

namespace {

const int JOB_INIT = -1, JOB_END = -2, JOB_ANALYSE = 1, JOB_FACTORISE = 2, JOB_SOLVE = 3;
const int USE_COMM_WORLD = -987654;

// The process's one MUMPS instance and the pattern its analysis was made for.
struct SharedMumps {
  DMUMPS_STRUC_C id;
  bool initialised = false;
  bool analysed = false;
  int sym = -1;
  int n = 0;
  vector<int> irn, jcn;        // the entries of the analysis, 1-based, in the order given
  const void *owner = nullptr; // the solver whose values are factorised now
  long analyses = 0, factorisations = 0;
};
SharedMumps shared;

int &ICNTL(int i) { return shared.id.icntl[i - 1]; }
double &CNTL(int i) { return shared.id.cntl[i - 1]; }
int INFO(int i) { return shared.id.info[i - 1]; }
int INFOG(int i) { return shared.id.infog[i - 1]; }

void Call(int job, long verb) {
  shared.id.job = job;
  ICNTL(1) = 6; ICNTL(2) = 6; ICNTL(3) = 6;
  ICNTL(4) = verb == 0 ? 0 : (int)min(max(verb - 2, 1L), 4L);
  dmumps_c(&shared.id);
}

void EndShared() {
  if (shared.initialised) {
    Call(JOB_END, 0);
    shared.initialised = false;
  }
  shared.analysed = false;
  shared.owner = nullptr;
}

// (Re)start the instance for a matrix of symmetry type sym (0 unsymmetric, 1 SPD,
// 2 general symmetric).
void InitShared(int sym, long verb) {
  if (shared.initialised && shared.sym == sym) return;
  EndShared();
  shared.id.par = 1;
  shared.id.sym = sym;
  shared.id.comm_fortran = USE_COMM_WORLD;
  Call(JOB_INIT, verb);
  if (INFO(1) != 0) throw ErrorExec("MUMPSREUSE: MUMPS initialisation failed", INFO(1));
  shared.initialised = true;
  shared.sym = sym;
  ICNTL(5) = 0;    // assembled matrix, entries in any order, duplicates summed
  ICNTL(7) = 7;    // ordering chosen by MUMPS (SCOTCH here), as FreeFEM's plugin does
  ICNTL(18) = 0;   // centralised matrix
}

long Analyses() { return shared.analyses; }
long Factorisations() { return shared.factorisations; }

}  // namespace

class SolveMUMPSReuse : public VirtualSolver<int, double> {
 public:
  static const int orTypeSol = 1 | 2 | 4 | 8 | 16;   // unsymmetric, symmetric, positive or not, sequential
  typedef HashMatrix<int, double> HMat;
  HMat &A;
  long verb;
  int cn, cs;
  int sym;
  vector<int> irn, jcn;
  vector<double> a;

  // A symmetric matrix (FreeFEM keeps half of it) is taken as positive definite (MUMPS
  // sym = 1), as FreeFEM's MUMPS_seq takes it.
  SolveMUMPSReuse(HMat &AA, const Data_Sparse_Solver &ds, Stack stack)
    : A(AA), verb(ds.verb), cn(0), cs(0), sym(AA.half ? 1 : 0) {}

  ~SolveMUMPSReuse() {
    if (shared.owner == this) shared.owner = nullptr;
  }

  // The matrix's entries as MUMPS takes them, in the matrix's own order (no sort).
  void fac_init() {
    ffassert(A.n == A.m);
    size_t nz = A.nnz;
    int shift = 1 - A.fortran;
    irn.resize(nz); jcn.resize(nz); a.resize(nz);
    for (size_t k = 0; k < nz; ++k) {
      irn[k] = A.i[k] + shift;
      jcn[k] = A.j[k] + shift;
      a[k] = A.aij[k];
    }
  }
  void fac_symbolic() {}
  void fac_numeric() { Factorise(); }

  bool SamePattern() const {
    return shared.analysed && shared.sym == sym && shared.n == A.n && shared.irn.size() == irn.size()
           && memcmp(shared.irn.data(), irn.data(), irn.size() * sizeof(int)) == 0
           && memcmp(shared.jcn.data(), jcn.data(), jcn.size() * sizeof(int)) == 0;
  }

  void Point() {
    shared.id.n = A.n;
    shared.id.nz = (int)irn.size();
    shared.id.irn = irn.data();
    shared.id.jcn = jcn.data();
    shared.id.a = a.data();
  }

  void Analyse() {
    Point();
    Call(JOB_ANALYSE, verb);
    if (INFO(1) != 0) {
      shared.analysed = false;
      throw ErrorExec("MUMPSREUSE: MUMPS analysis failed", INFO(1));
    }
    shared.analysed = true;
    shared.n = A.n;
    shared.irn = irn;
    shared.jcn = jcn;
    ++shared.analyses;
  }

  // Numerical factorisation of this matrix's values, analysing first when the pattern is
  // not the last analysis's. MUMPS's estimate of its workspace comes from the analysed
  // values; other values may pivot more: the relaxation is raised and the factorisation
  // retried, then the matrix analysed anew.
  void Factorise() {
    InitShared(sym, verb);
    shared.owner = nullptr;
    bool fresh = false;
    if (!SamePattern()) { Analyse(); fresh = true; }
    int relax = 20;
    for (int attempt = 0;; ++attempt) {
      Point();
      ICNTL(14) = relax;
      Call(JOB_FACTORISE, verb);
      int err = INFO(1);
      if (err == 0) break;
      bool memory = err == -8 || err == -9 || err == -14 || err == -15 || err == -17 || err == -20;
      if (memory && attempt < 3) { relax *= 2; continue; }
      if (!fresh) { Analyse(); fresh = true; relax = 20; attempt = -1; continue; }
      throw ErrorExec(err == -10 ? "MUMPSREUSE: the matrix is numerically singular (MUMPS INFO(1))"
                                 : "MUMPSREUSE: MUMPS factorisation failed (INFO(1))", err);
    }
    shared.owner = this;
    ++shared.factorisations;
  }

  void dosolver(double *x, double *b, int N, int trans) {
    if (shared.owner != this) Factorise();
    shared.id.icntl[9 - 1] = trans == 0;
    shared.id.nrhs = N;
    shared.id.lrhs = A.n;
    std::copy(b, b + (size_t)N * A.n, x);
    shared.id.rhs = x;
    Call(JOB_SOLVE, verb);
    if (INFO(1) != 0) throw ErrorExec("MUMPSREUSE: MUMPS solve failed", INFO(1));
  }

  void UpdateState() {
    if (A.GetReDoNumerics()) cn++;
    if (A.GetReDoSymbolic()) cs++;
    this->ChangeCodeState(A.n, cs, cn);
  }
};

static void Load_Init() {
  addsolver<SolveMUMPSReuse>("MUMPSREUSE", 40, 0);
  Global.Add("mumpsReuseAnalyses", "(", new OneOperator0<long>(Analyses));
  Global.Add("mumpsReuseFactorisations", "(", new OneOperator0<long>(Factorisations));
  ff_atend(EndShared);
}

LOADFUNC(Load_Init)
