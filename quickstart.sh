#!/usr/bin/env bash
# One command on a fresh machine: create .venv, install spherefast (with its test tools),
# and run the main job on the bundled recording: detect corners in every frame of
# recordings/fisheye_ros2.mcap and write out/keypoints.mcap (open it in Foxglove) plus an
# overlay PNG of the first frame. No server is needed.
set -euo pipefail
cd "$(dirname "$0")"
python3 -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -e '.[test]'
mkdir -p out
.venv/bin/spherefast-service process recordings/fisheye_ros2.mcap -o out/keypoints.mcap \
    --calib recordings/fisheye_ros2_calib.txt --mask recordings/fisheye_ros2_mask.png \
    --copy-input --overlay out/overlay.png --force "$@"
