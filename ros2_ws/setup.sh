#!/usr/bin/env bash
# Create ros2_ws/.venv and build src/ into ros2_ws/install.  Called by `make setup`.
#
# Two paths:
#  * /opt/ros/jazzy exists (a real ROS 2 Jazzy install): the venv sees the system packages
#    (rclpy, ros2cli, launch, rosbag2 ...), only requirements.txt is installed into it, and the
#    workspace builds against /opt/ros/jazzy.  The real `ros2` is used.
#  * otherwise: ROS 2 Jazzy comes from the ros-jazzy-* PyPI wheels of requirements-ros.txt,
#    their CMake export files are repointed at this machine's Python (fixup_wheel_cmake.py),
#    and the workspace's own `ros2` subset (pbf_tools) goes on PATH through env.sh.
# Idempotent: the venv is (re)made only when a requirements file changed; colcon is run by make
# only when a file under src/ changed.
set -euo pipefail
ws=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
venv=$ws/.venv
ros_distro_setup=${PBF_ROS_SETUP:-/opt/ros/jazzy/setup.bash}
python=${PBF_PYTHON:-python3}

stamp_inputs() {
  cat "$ws/requirements.txt" "$ws/requirements-ros.txt" "$ws/fixup_wheel_cmake.py" \
      "$ws/setup.sh"
  [[ -f $ros_distro_setup ]] && echo "real-ros:$ros_distro_setup"
  true
}
want=$(stamp_inputs | sha256sum | cut -d' ' -f1)

# Headless Chromium (Debian's package) opens the run reports in the tests.
if ! command -v chromium >/dev/null 2>&1; then
  if [[ $(id -u) == 0 ]] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing Debian's chromium (report tests)"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq && apt-get install -y -qq --no-install-recommends chromium >/dev/null \
      || echo "setup: chromium could not be installed; the report's browser test will fail" >&2
  else
    echo "setup: chromium missing (install Debian's chromium as root for the report test)" >&2
  fi
fi

# nftables: the split-host tests drop packets of the hosts' link with an nft rule (tc netem's
# qdisc is not in every kernel). Root only, like those tests (skipped elsewhere, with the reason).
if ! command -v nft >/dev/null 2>&1 && [[ $(id -u) == 0 ]] && command -v apt-get >/dev/null; then
  echo "setup: installing nftables (Debian package) for the split-host tests"
  export DEBIAN_FRONTEND=noninteractive
  apt-get -y -qq install nftables >/dev/null 2>&1 || \
    { apt-get -qq update >/dev/null 2>&1 && apt-get -y -qq install nftables >/dev/null 2>&1; } || \
    echo "setup: nftables could not be installed; the split-host tests will be skipped"
fi

if [[ -f $venv/.pbf_stamp && $(cat "$venv/.pbf_stamp") == "$want" ]]; then
  echo "setup: venv up to date ($venv)"
  exit 0
fi

echo "setup: creating $venv"
rm -rf "$venv"
if [[ -f $ros_distro_setup ]]; then
  echo "setup: real ROS 2 found at $ros_distro_setup, building against it"
  # shellcheck disable=SC1090
  set +u; source "$ros_distro_setup"; set -u
  /usr/bin/python3 -m venv --system-site-packages "$venv"
  "$venv/bin/python" -m pip install --quiet --upgrade pip
  "$venv/bin/python" -m pip install --quiet -r "$ws/requirements.txt"
  "$venv/bin/python" -m pip install --quiet colcon-common-extensions==0.3.0 || true
else
  echo "setup: no real ROS 2, installing the ros-jazzy-* wheels"
  "$python" -m venv "$venv"
  "$venv/bin/python" -m pip install --quiet --upgrade pip
  "$venv/bin/python" -m pip install --quiet -r "$ws/requirements-ros.txt" \
      -r "$ws/requirements.txt"
  "$venv/bin/python" "$ws/fixup_wheel_cmake.py" "$venv"
fi
echo "$want" > "$venv/.pbf_stamp"
echo "setup: venv ready"
