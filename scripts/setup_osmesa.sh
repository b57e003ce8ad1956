#!/usr/bin/env bash
# Headless software OpenGL without root: download Debian's libosmesa6 (and those of its
# dependencies that are not installed) with apt-get download and extract them into DIR
# (default .cache/osmesa).  nmpc_jax.render finds DIR/usr/lib/x86_64-linux-gnu by itself; other
# programs need the variables printed at the end.
#
#   bash scripts/setup_osmesa.sh [DIR]
#
# Needs apt-get / dpkg (Debian, Ubuntu).  Machines with Mesa's EGL (libegl-mesa0) or an NVIDIA
# driver do not need this: MUJOCO_GL=egl works there.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
dir="${1:-$root/.cache/osmesa}"
mkdir -p "$dir/debs"
dir="$(cd "$dir" && pwd)"
lib="$dir/usr/lib/x86_64-linux-gnu"
if [ ! -e "$lib/libOSMesa.so.8" ]; then
  missing=(libosmesa6)
  while read -r pkg; do
    status="$(dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null || true)"
    [ "$status" = "install ok installed" ] || missing+=("$pkg")
  done < <(apt-cache depends --recurse --no-recommends --no-suggests --no-conflicts \
             --no-breaks --no-replaces --no-enhances libosmesa6 | grep -v '^ ' | grep -v '^<' \
             | sort -u | grep -vx libosmesa6)
  echo "downloading: ${missing[*]}" >&2
  (cd "$dir/debs" && apt-get download "${missing[@]}" >&2)
  for deb in "$dir"/debs/*.deb; do dpkg -x "$deb" "$dir"; done
fi
if ldd "$lib/libOSMesa.so.8" 2>/dev/null | grep -q "not found"; then
  LD_LIBRARY_PATH="$lib" ldd "$lib/libOSMesa.so.8" | grep "not found" >&2 || true
fi
echo "export NMPC_OSMESA_DIR=$dir"
echo "export LD_LIBRARY_PATH=$lib\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}"
echo "export MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa"
