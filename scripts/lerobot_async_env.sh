#!/usr/bin/env bash
# The LeRobot async-inference environment: LeRobot 0.4.4's robot client (lerobot.async_inference; LeRobot 0.5+ replaced
# it), layered on the LeRobot environment of scripts/lerobot_env.sh, for tests/policies/test_lerobot_async.py (LeRobot's
# own RobotClient driving `eventsae serve --grpc-port`). A venv of the same Python whose own site-packages shadow the
# base's: lerobot 0.4.4 without its dependencies, grpcio and protobuf as its grpcio-dep extra pins them, and the few
# packages it needs in older releases than LeRobot 0.7 has (transformers 4, datasets < 4.2, diffusers < 0.36).
# Usage: scripts/lerobot_async_env.sh BASE_VENV [VENV_DIR] (default .venv-lerobot-async)
set -euo pipefail
cd "$(dirname "$0")/.."
BASE="${1:?usage: lerobot_async_env.sh BASE_VENV [VENV_DIR]}"
VENV="${2:-.venv-lerobot-async}"
BASE="$(cd "$BASE" && pwd)"
PY="$("$BASE/bin/python" -c 'import sys; print(sys._base_executable)')"
"$PY" -m venv "$VENV"
SITE="$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
"$BASE/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])' > "$SITE/zz_lerobot_base.pth"
"$VENV/bin/python" -m pip install -q --no-deps "lerobot==0.4.4"
"$VENV/bin/python" -m pip install -q "grpcio==1.73.1" "protobuf>=6.31.1,<6.32" pyserial deepdiff av \
  "transformers>=4.53,<5" "datasets>=4.0,<4.2" "diffusers>=0.27.2,<0.36"
"$VENV/bin/python" -m pip install -q --no-deps -e .  # .pth files of the base (its editable eventsae) are not read here
"$VENV/bin/python" -c "from lerobot.async_inference.robot_client import RobotClient; import eventsae.serve.lerobot_grpc" \
  && echo "LeRobot async-inference environment ready: $VENV (on $BASE)"
