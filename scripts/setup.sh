#!/usr/bin/env bash
# One-time set-up of a fresh machine; idempotent (each step leaves a stamp and is
# skipped when its inputs have not changed). Usage: scripts/setup.sh
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
VENV=$ROOT/.venv
STAMPS=$VENV/.stamps
PY=${PYTHON:-python3}
export ANNY_CACHE_DIR=$ROOT/.cache/anny

step() { printf '\033[1m[setup]\033[0m %s\n' "$*"; }
stamp_ok() { [ -f "$STAMPS/$1" ] && [ "$(cat "$STAMPS/$1")" = "$2" ]; }
stamp_set() { mkdir -p "$STAMPS"; echo "$2" > "$STAMPS/$1"; }
quiet_pip() { grep -v '^WARNING: Location' || true; }  # pipefail keeps pip's own status
hash_of() { cat "$@" 2>/dev/null | sha256sum | cut -c1-16; }

# 1. Debian packages (EGL/Mesa for the headless renderer).
APT_PACKAGES="cmake g++ libegl1 libegl-mesa0 libgl1-mesa-dri libgles2"
if ! stamp_ok apt "$APT_PACKAGES"; then
  missing=$(for p in $APT_PACKAGES; do dpkg -s "$p" >/dev/null 2>&1 || echo "$p"; done)
  if [ -n "$missing" ]; then
    step "installing Debian packages: $missing"
    SUDO=""; [ "$(id -u)" = 0 ] || SUDO=sudo
    $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $missing >/dev/null
  fi
  stamp_set apt "$APT_PACKAGES"
fi

# 2. Virtual environment with pinned Python dependencies.
if [ ! -x "$VENV/bin/python" ]; then
  step "creating virtual environment in .venv"
  "$PY" -m venv "$VENV"
fi
REQ_HASH=$(hash_of requirements.txt pyproject.toml)
if ! stamp_ok pip "$REQ_HASH"; then
  step "installing Python dependencies (about a minute)"
  "$VENV/bin/pip" install -q --upgrade pip 2>&1 | quiet_pip
  "$VENV/bin/pip" install -q -r requirements.txt 2>&1 | quiet_pip
  "$VENV/bin/pip" install -q --no-deps -e . >/dev/null 2>&1 || "$VENV/bin/pip" install --no-deps -e .
  stamp_set pip "$REQ_HASH"
fi

# 2b. MediaPipe pose for the image-based HPS backend (installed without its numpy<2 pin).
MP_HASH=$(hash_of scripts/install_mediapipe.sh requirements.txt)
if ! stamp_ok mediapipe "$MP_HASH"; then
  scripts/install_mediapipe.sh "$VENV"
  stamp_set mediapipe "$MP_HASH"
fi

# 3. Custom messages, built with ament_cmake into the venv prefix.
MSG_HASH=$(hash_of msgs/cha_msgs/package.xml msgs/cha_msgs/CMakeLists.txt msgs/cha_msgs/msg/*.msg)
if ! stamp_ok msgs "$MSG_HASH"; then
  step "building msgs/cha_msgs into the venv"
  PYINC=$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')
  NPINC=$("$VENV/bin/python" -c 'import numpy; print(numpy.get_include())')
  # The ROS wheels' CMake exports hard-code their build host's include paths.
  grep -rlE '/opt/python/cp311-cp311/include/python3.11|/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include' \
      "$VENV/share" --include='*.cmake' 2>/dev/null | while read -r f; do
    sed -i -e "s#/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include#$NPINC#g" \
           -e "s#/opt/python/cp311-cp311/include/python3.11#$PYINC#g" "$f"
  done || true
  BUILD=$ROOT/.cache/build/cha_msgs
  rm -rf "$BUILD"; mkdir -p "$BUILD"
  export AMENT_PREFIX_PATH=$VENV
  cmake -S msgs/cha_msgs -B "$BUILD" -DCMAKE_INSTALL_PREFIX="$VENV" \
        -DPython3_EXECUTABLE="$VENV/bin/python" -DBUILD_TESTING=OFF >"$BUILD.log" 2>&1 \
    && cmake --build "$BUILD" -j2 >>"$BUILD.log" 2>&1 \
    && cmake --install "$BUILD" >>"$BUILD.log" 2>&1 \
    || { echo "message build failed, see $BUILD.log" >&2; tail -30 "$BUILD.log" >&2; exit 1; }
  "$VENV/bin/python" -c 'from cha_msgs.msg import BodyParams, AvatarModel' \
    || { echo "cha_msgs does not import after the build" >&2; exit 1; }
  stamp_set msgs "$MSG_HASH"
fi

# 4. Body model cache (anny builds its compact model data once, about 2 minutes).
if ! compgen -G "$ANNY_CACHE_DIR/v*/build_compact_model_data_*.safetensors" >/dev/null; then
  step "building the anny body-model cache in .cache/anny (one time, about 2 minutes)"
  "$VENV/bin/python" -c "from cha_core.body.anny_backend import build_cache; build_cache()"
fi

# 5. Tool settings: no usage analytics from rerun.
if ! stamp_ok rerun-analytics 1; then
  "$VENV/bin/rerun" analytics disable >/dev/null 2>&1 || true
  stamp_set rerun-analytics 1
fi
step "ready"
