#!/usr/bin/env bash
# Install MediaPipe pose (the image-based HPS backend) into the project venv; idempotent.
#
# mediapipe 0.10.21 is the last release with `mediapipe.solutions` and bundled models, but it
# declares numpy<2 while rerun-sdk needs numpy>=2. It runs correctly with numpy 2, so it is
# installed without its dependency metadata plus the requirements the pose solution imports
# (opencv comes from requirements.txt as opencv-python-headless). The lite and heavy pose
# landmark models are not in the wheel: they come from the npm package @mediapipe/pose and are
# copied next to the bundled full model. Also installs Debian's opencv-doc (real test photos,
# messi5.jpg) when apt is available.
#
# Usage: scripts/install_mediapipe.sh [VENV]   (default .venv of the repository)
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${1:-$PWD/.venv}
PIP="$VENV/bin/pip"
PYTHON="$VENV/bin/python"
NPM_POSE_VERSION=0.5.1675469404

step() { printf '\033[1m[mediapipe]\033[0m %s\n' "$*"; }

if ! "$PYTHON" -c 'import mediapipe, google.protobuf, absl, flatbuffers, sentencepiece' 2>/dev/null \
   || [ "$("$PYTHON" -c 'import mediapipe; print(mediapipe.__version__)')" != 0.10.21 ]; then
  step "installing mediapipe 0.10.21 (without its numpy<2 pin) and its requirements"
  "$PIP" install -q --no-deps mediapipe==0.10.21
  "$PIP" install -q --no-deps absl-py==2.5.1 flatbuffers==26.12.11 protobuf==4.25.9 sentencepiece==0.2.3
fi

MODEL_DIR=$("$PYTHON" -c 'import mediapipe, pathlib; print(pathlib.Path(mediapipe.__file__).parent / "modules" / "pose_landmark")')
if [ ! -s "$MODEL_DIR/pose_landmark_lite.tflite" ] || [ ! -s "$MODEL_DIR/pose_landmark_heavy.tflite" ]; then
  step "fetching the lite and heavy pose models (npm @mediapipe/pose@$NPM_POSE_VERSION)"
  command -v npm >/dev/null || { echo "npm is needed for the lite/heavy pose models" >&2; exit 1; }
  WORK=$(mktemp -d)
  trap 'rm -rf "$WORK"' EXIT
  (cd "$WORK" && npm pack --silent "@mediapipe/pose@$NPM_POSE_VERSION" >/dev/null && tar xzf mediapipe-pose-*.tgz)
  cp "$WORK/package/pose_landmark_lite.tflite" "$WORK/package/pose_landmark_heavy.tflite" "$MODEL_DIR/"
fi

if [ ! -f /usr/share/doc/opencv-doc/examples/data/messi5.jpg ] && command -v apt-get >/dev/null; then
  step "installing Debian opencv-doc (test photographs)"
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO=sudo
  { $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq opencv-doc >/dev/null; } \
    || echo "opencv-doc could not be installed: the messi5.jpg overlay will be skipped" >&2
fi

"$PYTHON" - <<'EOF'
import numpy as np
from mediapipe.python.solutions import pose
with pose.Pose(static_image_mode=True, model_complexity=0) as estimator:
    estimator.process(np.zeros((64, 64, 3), np.uint8))
print("[mediapipe] ready: mediapipe", __import__("mediapipe").__version__, "with numpy", np.__version__)
EOF
