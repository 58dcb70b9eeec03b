#!/usr/bin/env bash
# colcon build of src/ into ros2_ws/{build,install,log} (outside the source tree).
set -euo pipefail
ws=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
# shellcheck disable=SC1091
source "$ws/env.sh" --no-workspace
cd "$ws"
colcon --log-base "$ws/log" build --base-paths "$ws/../src" --build-base "$ws/build" \
  --install-base "$ws/install" --symlink-install \
  --event-handlers console_cohesion- console_stderr- status- summary+ "$@"
# The plant's compiled engine and the control model's kernels (numba): compiled once here into
# their on-disk cache, so that no node or test pays the compile time and concurrent processes
# share the cache.
echo "build: compiling the simulated plant's engine (numba, cached)"
set +u
# shellcheck disable=SC1091
source "$ws/env.sh"
set -u
python -c 'from pbf_core.plant import compile_engine; print(f"build: {compile_engine():.1f} s")'
echo "build: compiling the control model's kernels (numba, cached)"
python -c 'from pbf_core.control_model import compile_kernels as c; print(f"build: {c():.1f} s")'
touch "$ws/install/.pbf_stamp"
