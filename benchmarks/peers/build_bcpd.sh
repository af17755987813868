#!/bin/sh
# Build BCPD (Hirose, TPAMI 2021; github.com/ohirose/bcpd) OUTSIDE the repository, for
# benchmarks/bench_cpd.py. Usage: benchmarks/peers/build_bcpd.sh [SRC_SNAPSHOT] [DEST]
#   SRC_SNAPSHOT: a clone (or bare mirror) of ohirose/bcpd; default: clone it from GitHub.
#   DEST: build folder, default /work/peers/bcpd. Needs gcc, make, OpenBLAS/LAPACK
#   (Debian/Ubuntu: apt-get install -y liblapack-dev libopenblas-dev).
# Then: export SHAPESPACE_BCPD=DEST/bcpd (or pass --bcpd to the benchmark).
set -eu
src=${1:-https://github.com/ohirose/bcpd}
dest=${2:-/work/peers/bcpd}
mkdir -p "$dest"
if [ -d "$src/objects" ] || [ -f "$src/HEAD" ]; then  # a bare mirror: export the sources only
  git --git-dir="$src" archive HEAD base register makefile LICENSE.md | tar x -C "$dest"
else
  tmp=$(mktemp -d); git clone -q --depth 1 "$src" "$tmp/bcpd"
  (cd "$tmp/bcpd" && tar cf - base register makefile LICENSE.md) | tar x -C "$dest"
  rm -rf "$tmp"
fi
make -C "$dest"
echo "built $dest/bcpd"
