// cemgran_files.cpp -- directories and atomic renames for the FreeFEM programs, without a shell.
//
// The programs write their states and checkpoints as a temporary file renamed into place
// once complete, so that a kill leaves either the whole file or none. FreeFEM has no rename
// of its own, and its exec("mv ...") would hand the paths to a shell, where a space, a quote
// or a semicolon in a run directory's name breaks the command or runs another. These two
// functions call the C library directly, with the paths as data:
//
//   load "cemgran_files"
//   makeDirectory(path)        // mkdir -p; returns 0 on success (an existing directory
//                              // included), else errno
//   renameFile(from, to)       // rename(2): atomic within one file system; 0 or errno
//
// Built by cemgran.freefem.build_plugin (needs libfreefem++-dev and g++):
// cemgran-build: -O2

//ff-c++-LIBRARY-dep:
//ff-c++-cpp-dep:

#include <cerrno>
#include <cstdio>
#include <string>
#include <sys/stat.h>
#include <sys/types.h>
using namespace std;

#include "ff++.hpp"
#include "AFunction_ext.hpp"

namespace {

long MakeDirectory(string *const &path) {
  const string &p = *path;
  if (p.empty()) return EINVAL;
  // every prefix ending before a '/', then the whole path
  for (size_t i = 1; i <= p.size(); ++i) {
    if (i < p.size() && p[i] != '/') continue;
    string prefix = p.substr(0, i);
    if (mkdir(prefix.c_str(), 0777) != 0 && errno != EEXIST) return errno;
  }
  struct stat st;
  if (stat(p.c_str(), &st) != 0) return errno;
  return S_ISDIR(st.st_mode) ? 0 : ENOTDIR;
}

long RenameFile(string *const &from, string *const &to) {
  return rename(from->c_str(), to->c_str()) == 0 ? 0 : errno;
}

}  // namespace

static void Load_Init() {
  Global.Add("makeDirectory", "(", new OneOperator1_<long, string *>(MakeDirectory));
  Global.Add("renameFile", "(", new OneOperator2_<long, string *, string *>(RenameFile));
}

LOADFUNC(Load_Init)
