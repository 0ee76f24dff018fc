#!/bin/sh
# Generate and install tf2_msgs (its one message, TFMessage) into a venv that has ROS 2 Jazzy
# from PyPI wheels, where tf2_msgs is not published. Usage: interfaces/build.sh VENV BUILD_DIR
# Does nothing when tf2_msgs is already importable from elsewhere (a full ROS install).
set -eu
venv=$(cd "$1" && pwd)
build=$2
here=$(cd "$(dirname "$0")" && pwd)
py="$venv/bin/python"
where=$("$py" -c "import tf2_msgs.msg, os; print(os.path.dirname(tf2_msgs.__file__))" 2>/dev/null || true)
case "$where" in
  "$venv"/*|"") ;;
  *) echo "tf2_msgs found at $where: not generating it"; exit 0 ;;
esac
for tool in cmake cc c++; do
  if ! command -v "$tool" >/dev/null 2>&1; then
    echo "interfaces/build.sh: '$tool' not found; generating tf2_msgs for /tf needs cmake and a C/C++ compiler (Debian: apt install cmake g++)" >&2
    exit 1
  fi
done
export AMENT_PREFIX_PATH="$venv" CMAKE_PREFIX_PATH="$venv" PATH="$venv/bin:$PATH"
mkdir -p "$build"
log="$build/tf2_msgs.log"
if ! { cmake -S "$here/tf2_msgs" -B "$build/tf2_msgs" -DCMAKE_INSTALL_PREFIX="$venv" \
         -DPython3_EXECUTABLE="$py" -DBUILD_TESTING=OFF \
       && cmake --build "$build/tf2_msgs" -j2 && cmake --install "$build/tf2_msgs"; } >"$log" 2>&1; then
  tail -30 "$log" >&2
  echo "interfaces/build.sh: generating tf2_msgs failed; the whole log is $log" >&2
  exit 1
fi
"$py" -c "from tf2_msgs.msg import TFMessage; TFMessage()"
echo "tf2_msgs generated into $venv"
