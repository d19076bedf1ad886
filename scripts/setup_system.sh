#!/usr/bin/env bash
# Install what pip cannot: libLLVM >= 19 for Mitsuba/Dr.Jit's LLVM backend (15 and 16 abort with
# "Cannot select: fmaximum", 14 is too old) and a C++ compiler for torch.compile's CPU kernels
# (polarimetry.frame_features(compile=True); optional: only a warning when it cannot be installed).
# Idempotent: does nothing when both are present.
set -euo pipefail

have_llvm() {
  local f
  for f in /usr/lib/x86_64-linux-gnu/libLLVM-{19,20,21,22}*.so* /usr/lib/aarch64-linux-gnu/libLLVM-{19,20,21,22}*.so* \
           /usr/lib/x86_64-linux-gnu/libLLVM.so.{19,20,21,22}* /usr/lib/aarch64-linux-gnu/libLLVM.so.{19,20,21,22}*; do
    [ -e "$f" ] && { echo "$f"; return 0; }
  done
  return 1
}

missing=()
if lib=$(have_llvm); then
  echo "setup: libLLVM found: $lib"
else
  missing+=(libllvm19)
fi
if command -v g++ >/dev/null 2>&1 || command -v c++ >/dev/null 2>&1; then
  echo "setup: C++ compiler found: $(command -v g++ || command -v c++)"
else
  missing+=(g++)
fi
[ ${#missing[@]} -eq 0 ] && exit 0

need_llvm() { [[ " ${missing[*]} " == *" libllvm19 "* ]]; }
cannot() {  # $1: why; fatal only when libLLVM is among the missing
  if need_llvm; then
    echo "setup: libLLVM >= 19 is missing and $1." >&2
    echo "       Ask an administrator for: apt-get install ${missing[*]}  (Debian 12 / Ubuntu 24.04)" >&2
    echo "       or point DRJIT_LIBLLVM_PATH at an existing libLLVM-19+.so" >&2
    exit 1
  fi
  echo "setup: warning: no C++ compiler and $1: compile=True paths will not work (install g++)" >&2
  exit 0
}
if [ "$(id -u)" -ne 0 ] && ! command -v sudo >/dev/null 2>&1; then
  cannot "this user cannot install packages"
fi
SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
command -v apt-get >/dev/null 2>&1 || cannot "there is no apt-get here (use your package manager)"
echo "setup: installing ${missing[*]}"
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
if need_llvm; then
  have_llvm >/dev/null || { echo "setup: libllvm19 installed but not found on disk" >&2; exit 1; }
  echo "setup: libLLVM installed: $(have_llvm)"
fi
