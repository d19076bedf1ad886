#!/usr/bin/env bash
# Install what pip cannot: libLLVM >= 19 for Mitsuba/Dr.Jit's LLVM backend (15 and 16 abort with
# "Cannot select: fmaximum", 14 is too old). Idempotent: does nothing when a suitable libLLVM exists.
set -euo pipefail

have_llvm() {
  local f
  for f in /usr/lib/x86_64-linux-gnu/libLLVM-{19,20,21,22}*.so* /usr/lib/aarch64-linux-gnu/libLLVM-{19,20,21,22}*.so* \
           /usr/lib/x86_64-linux-gnu/libLLVM.so.{19,20,21,22}* /usr/lib/aarch64-linux-gnu/libLLVM.so.{19,20,21,22}*; do
    [ -e "$f" ] && { echo "$f"; return 0; }
  done
  return 1
}

if lib=$(have_llvm); then
  echo "setup: libLLVM found: $lib"
  exit 0
fi

if [ "$(id -u)" -ne 0 ] && ! command -v sudo >/dev/null 2>&1; then
  echo "setup: libLLVM >= 19 is missing and this user cannot install packages." >&2
  echo "       Ask an administrator for: apt-get install libllvm19  (Debian 12 / Ubuntu 24.04)" >&2
  echo "       or point DRJIT_LIBLLVM_PATH at an existing libLLVM-19+.so" >&2
  exit 1
fi
SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
if ! command -v apt-get >/dev/null 2>&1; then
  echo "setup: no apt-get here: install LLVM >= 19 with your package manager and set DRJIT_LIBLLVM_PATH" >&2
  exit 1
fi
echo "setup: installing libllvm19 (Mitsuba's LLVM backend needs libLLVM >= 19)"
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libllvm19 >/dev/null
have_llvm >/dev/null || { echo "setup: libllvm19 installed but not found on disk" >&2; exit 1; }
echo "setup: libLLVM installed: $(have_llvm)"
