#!/usr/bin/env bash
# Create .venv from nothing: Debian packages where missing, torch==2.13.0 (CPU) first,
# then the package with its extras, then expose Debian's OpenVDB bindings inside .venv.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}

need=()
for pkg in libusb-1.0-0 libgomp1 python3-openvdb libopenvdb-tools; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
if ((${#need[@]})); then
  if [[ $(id -u) -eq 0 ]]; then
    echo "setup: apt-get install ${need[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
  else
    echo "setup: warning: missing Debian packages ${need[*]} (not root: install them by hand)" >&2
  fi
fi

if [[ ! -x .venv/bin/python ]]; then
  "$PYTHON" -m venv .venv
fi
# pip's notes about local index folders that do not exist are noise here
pipq() { .venv/bin/python -m pip install -q "$@" 2>&1 | { grep -v "is ignored: it is neither a file nor a directory" || true; }; }
pipq --upgrade pip >/dev/null
# torch first and pinned: a bare or open range would pull a multi-GB CUDA build
pipq torch==2.13.0
pipq -e ".[test,dev,train,render,baselines,bench]"

# Debian's python3-openvdb (OpenVDB 10, module pyopenvdb) is built for Python 3.11:
# link its extension module into the venv when the venv's Python matches.
site=$(.venv/bin/python -c 'import site; print(site.getsitepackages()[0])')
so=$(ls /usr/lib/python3/dist-packages/pyopenvdb.cpython-*.so 2>/dev/null | head -n1 || true)
if [[ -n $so ]] && ! .venv/bin/python -c 'import openvdb' 2>/dev/null; then
  tag=$(.venv/bin/python -c 'import sysconfig; print(sysconfig.get_config_var("EXT_SUFFIX"))')
  if [[ $so == *"$tag" ]]; then
    ln -sf "$so" "$site/"
  else
    echo "setup: warning: $so does not match this Python ($tag); VDB output disabled" >&2
  fi
fi
.venv/bin/python -c 'import o3d_fluidsurf, open3d, torch; print("setup: o3d_fluidsurf", o3d_fluidsurf.__version__, "torch", torch.__version__, "open3d", open3d.__version__)'
# Compile every numba kernel once now (about a minute) so that the first reconstruct,
# and every fresh process of this install, loads them from the cache instead
# (o3d-fluidsurf warmup, o3d_fluidsurf/cli/warmup.py; rerun it after editing a kernel module).
.venv/bin/python -m o3d_fluidsurf warmup || echo "setup: warning: the kernel warm-up failed; kernels compile on first use" >&2
touch .venv/.installed
