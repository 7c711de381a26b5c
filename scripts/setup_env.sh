#!/usr/bin/env bash
# Creates the project venv from nothing: wheels, the msg_defs interface package, the package.
# Usage: scripts/setup_env.sh [VENV_DIR]   (default: .venv at the repository root)
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$(realpath -m "${1:-$root/.venv}")"   # absolute: cmake runs elsewhere
python_bin="${PYTHON:-}"
if [[ -z "$python_bin" ]]; then
  for candidate in python3.11 python3; do
    if command -v "$candidate" >/dev/null && "$candidate" -c 'import sys; assert sys.version_info[:2] >= (3, 10)' 2>/dev/null; then
      python_bin="$(command -v "$candidate")"; break
    fi
  done
fi
[[ -n "$python_bin" ]] || { echo "setup: no Python >= 3.10 found (set PYTHON=...)" >&2; exit 1; }

echo "setup: venv $venv with $("$python_bin" --version)"
[[ -x "$venv/bin/python" ]] || "$python_bin" -m venv "$venv"
"$venv/bin/python" -m pip install --quiet --upgrade pip
"$venv/bin/python" -m pip install --quiet -r "$root/requirements.txt"

# The message wheels' cmake exports name the wheel build machine's Python and numpy
# include folders; point them at this venv's before configuring (idempotent).
py_inc="$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')"
np_inc="$("$venv/bin/python" -c 'import numpy; print(numpy.get_include())')"
{ grep -rlE '/opt/python/cp3[0-9]+-cp3[0-9]+' "$venv/share" --include='*.cmake' 2>/dev/null || true; } \
  | while read -r f; do
      sed -i -E \
        -e "s#/opt/python/cp3[0-9]+-cp3[0-9]+/lib/python3\.[0-9]+/site-packages/numpy/_core/include#$np_inc#g" \
        -e "s#/opt/python/cp3[0-9]+-cp3[0-9]+/include/python3\.[0-9]+#$py_inc#g" "$f"
    done

echo "setup: building the msg_defs interface package (overlay_msgs)"
build="$root/build/msg_defs"
rm -rf "$build"                    # never reuse a cache made for another venv
mkdir -p "$root/build"
cmake -S "$root/msg_defs" -B "$build" -DCMAKE_PREFIX_PATH="$venv" \
  -DCMAKE_INSTALL_PREFIX="$venv" -DPython3_EXECUTABLE="$venv/bin/python" \
  -DBUILD_TESTING=OFF -DCMAKE_BUILD_TYPE=Release >"$build.log" 2>&1 \
  || { echo "setup: cmake configure failed, see $build.log" >&2; exit 1; }
cmake --build "$build" -j "$(nproc)" >>"$build.log" 2>&1 \
  || { echo "setup: msg build failed, see $build.log" >&2; exit 1; }
cmake --install "$build" >>"$build.log" 2>&1
"$venv/bin/python" -c 'from overlay_msgs.msg import TrackedKeypoints, RegistrationStatus'

"$venv/bin/python" -m pip install --quiet --no-deps -e "$root"
echo "setup: done; activate with: source $venv/bin/activate"
